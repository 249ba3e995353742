"""The one way this project reads a torch checkpoint file: ``torch.load(weights_only=True)``.

Checkpoints are shared between people (trainer runs, text-motion evaluators, correspondence
models); a full pickle runs whatever callable it names when loaded. The weights-only unpickler
builds tensors, containers, numbers and strings and nothing else, so a file that would run code
is refused before anything in it runs. Checkpoints this project wrote before it saved plain data
only hold two more kinds of value, both allowed here and nothing beyond them: torch's version
string (``TorchVersion``, a ``str``) and numpy arrays of numbers (feature statistics).
"""

from __future__ import annotations

import io
import os
from typing import Any


def _legacy_globals() -> list:
    import numpy as np
    import torch

    allowed: list = [torch.torch_version.TorchVersion, np.ndarray, np.dtype]
    core = getattr(np, "_core", None) or np.core  # numpy 2 moved the reconstructor; 1.x has np.core
    allowed.append(core.multiarray._reconstruct)
    for name in ("Float32DType", "Float64DType", "Int64DType", "Int32DType", "BoolDType"):
        if hasattr(np, "dtypes") and hasattr(np.dtypes, name):
            allowed.append(getattr(np.dtypes, name))
    return allowed


def load_checkpoint_data(source: str | os.PathLike | bytes, what: str, kind: str = "a torch checkpoint") -> Any:
    """The plain data (dicts, lists, tensors, numbers, strings) in the torch file ``source`` (a
    path or its bytes), read with the weights-only unpickler, on the CPU. ValueError naming
    ``what``: "refused" when it would build anything else (a pickle that calls a function; nothing
    in it is run), "not ``kind``" when it is unreadable (truncated, not a torch file)."""
    import pickle

    import torch

    f = io.BytesIO(source) if isinstance(source, (bytes, bytearray)) else source
    try:
        with torch.serialization.safe_globals(_legacy_globals()):
            return torch.load(f, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 -- refused, truncated, or not a torch file
        lines = str(exc).splitlines()
        named = next((ln.strip() for ln in lines if "GLOBAL" in ln), None)  # the global it would have called
        if isinstance(exc, pickle.UnpicklingError) and named:
            raise ValueError(f"{what}: refused: it holds more than tensors and plain values, and loading it "
                             f"could run code ({named[:200]})") from None
        raise ValueError(f"{what}: not {kind}, unreadable ({type(exc).__name__}: {(lines[0] if lines else '')[:160]})"
                         ) from None
