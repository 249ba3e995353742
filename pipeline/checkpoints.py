"""The one checkpoint format of this project, and the one way it reads a torch file.

Checkpoints are shared between people (trainer runs, text-motion evaluators, correspondence
models). Each is a torch file of exactly two entries (:func:`checkpoint_bytes`): ``light_hoi``, a
JSON string with the checkpoint's kind, its format version, its configuration and provenance, and
``tensors``, a flat dict of named tensors; ``torch.load(path, weights_only=True)["light_hoi"]``
shows what a file is without this code. :func:`read_checkpoint` is the loader of all three kinds.

A full pickle runs whatever callable it names when loaded. Every file is read with the
weights-only unpickler (:func:`load_checkpoint_data`), which builds tensors, containers, numbers
and strings and nothing else, so a file that would run code is refused before anything in it
runs. Checkpoints this project wrote before the JSON format (nested torch dicts) still read,
named as such (:attr:`CheckpointData.legacy`); they hold two more kinds of value, both allowed
here and nothing beyond them: torch's version string (``TorchVersion``, a ``str``) and numpy
arrays of numbers (feature statistics).
"""

from __future__ import annotations

import io
import os
from dataclasses import dataclass
from typing import Any, Callable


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


# --------------------------------------------------------------------------- the one format

FORMAT_KEY = "light_hoi"  # the JSON of a checkpoint: kind, format version, and everything but the tensors
KINDS = ("run", "evaluator", "correspondence")
_TENSOR = "$tensor"  # {"$tensor": name}: the tensor stored under ``name``
_PAIRS = "$pairs"  # {"$pairs": [[key, value], ...]}: a mapping whose keys are not all strings (optimiser state)


@dataclass(frozen=True)
class CheckpointData:
    """What a checkpoint file holds: its ``kind`` (one of :data:`KINDS`), the ``format`` version
    of that kind, and ``payload``, the nested dict of plain values and tensors that was written.
    ``legacy``: the file is a torch dict this project wrote before the JSON format (read with the
    weights-only unpickler all the same); ``describe`` names which."""

    kind: str
    format: int
    payload: dict
    legacy: bool = False

    def describe(self) -> str:
        return (f"an older {self.kind} checkpoint of this project (a torch dict of format {self.format}, "
                "before the JSON header), read as such" if self.legacy
                else f"{_a(self.kind)} checkpoint of format {self.format}")


def _a(kind: str) -> str:
    return f"{'an' if str(kind)[:1] in 'aeiou' else 'a'} {kind}"


def _split(value: Any, path: str, tensors: dict) -> Any:
    import torch

    if isinstance(value, torch.Tensor):
        name = path or "value"
        if name in tensors:
            raise ValueError(f"checkpoint field {name}: two tensors would share this name")
        t = value.detach().cpu()
        if not t.is_contiguous() or t.untyped_storage().nbytes() != t.numel() * t.element_size():
            t = t.clone(memory_format=torch.contiguous_format)  # a view: its own values only, not its base's
        tensors[name] = t
        return {_TENSOR: name}
    child = lambda key: f"{path}/{key}" if path else str(key)  # noqa: E731  (the tensor names: payload paths)
    if isinstance(value, dict):
        if all(isinstance(k, str) for k in value):
            return {k: _split(v, child(k), tensors) for k, v in value.items()}
        return {_PAIRS: [[k, _split(v, child(k), tensors)] for k, v in value.items()]}
    if isinstance(value, (list, tuple)):
        return [_split(v, child(i), tensors) for i, v in enumerate(value)]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"checkpoint field {path or '<top>'}: {type(value).__name__} is neither a tensor nor a plain value")


def _join(value: Any, tensors: dict, used: set, where: str) -> Any:
    if isinstance(value, dict):
        if set(value) == {_TENSOR}:
            name = value[_TENSOR]
            if name not in tensors:
                raise ValueError(f"{where}: damaged: its JSON names tensor {name!r}, which the file does not hold")
            used.add(name)
            return tensors[name]
        if set(value) == {_PAIRS}:
            return {k: _join(v, tensors, used, where) for k, v in value[_PAIRS]}
        return {k: _join(v, tensors, used, where) for k, v in value.items()}
    if isinstance(value, list):
        return [_join(v, tensors, used, where) for v in value]
    return value


def checkpoint_bytes(kind: str, format: int, payload: dict) -> bytes:
    """The bytes of a checkpoint file: a torch file holding exactly two entries, ``light_hoi`` (a
    JSON string: ``kind``, ``format`` and ``payload`` with each tensor replaced by a reference)
    and ``tensors`` (a flat dict, name -> tensor, names the payload's paths: ``model/layers.0.self_attn.q.weight``).
    Tensors are moved to the CPU. TypeError naming the field that is neither a tensor nor a plain
    value. The same payload gives the same bytes."""
    import json

    import torch

    if kind not in KINDS:
        raise ValueError(f"checkpoint kind: must be one of {KINDS}, got {kind!r}")
    tensors: dict = {}
    skeleton = _split(payload, "", tensors)
    header = json.dumps({"kind": kind, "format": int(format), "payload": skeleton}, allow_nan=True)
    buf = io.BytesIO()
    torch.save({FORMAT_KEY: header, "tensors": tensors}, buf)
    return buf.getvalue()


def read_checkpoint(source: str | os.PathLike | bytes, kind: str, what: str,
                    legacy_format: Callable[[dict], int | None] | None = None) -> CheckpointData:
    """The checkpoint of ``kind`` in ``source`` (a path or the file's bytes), read without running
    anything (:func:`load_checkpoint_data`). A file of :func:`checkpoint_bytes` is checked whole:
    two entries, a JSON header naming ``kind``, every referenced tensor present and no other.
    A torch dict this project wrote before that format is read when ``legacy_format(dict)`` gives
    its format number (None: not one of ours). ValueError naming ``what`` for anything else:
    refused, unreadable, another kind of checkpoint, damaged."""
    import json

    import torch

    raw = load_checkpoint_data(source, what, f"{_a(kind)} checkpoint")
    if isinstance(raw, dict) and FORMAT_KEY in raw:
        tensors = raw.get("tensors")
        if (set(raw) != {FORMAT_KEY, "tensors"} or not isinstance(raw[FORMAT_KEY], str) or not isinstance(tensors, dict)
                or not all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in tensors.items())):
            raise ValueError(f"{what}: damaged: a checkpoint holds '{FORMAT_KEY}' (JSON) and 'tensors' (name -> tensor) only")
        try:
            header = json.loads(raw[FORMAT_KEY])
            found, fmt, skeleton = header["kind"], int(header["format"]), header["payload"]
        except (ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"{what}: damaged: its JSON header does not read ({type(exc).__name__}: {str(exc)[:120]})") from None
        if found != kind:
            raise ValueError(f"{what}: {_a(found)} checkpoint, not {_a(kind)} checkpoint")
        used: set = set()
        try:
            payload = _join(skeleton, tensors, used, what)
        except (TypeError, ValueError, AttributeError) as exc:
            message = str(exc) if str(exc).startswith(what) else f"{what}: damaged: its JSON does not read as a checkpoint ({exc})"
            raise ValueError(message[:300]) from None
        if not isinstance(payload, dict):
            raise ValueError(f"{what}: damaged: its payload is {type(payload).__name__}, not a mapping")
        if used != set(tensors):
            raise ValueError(f"{what}: damaged: it holds tensors its JSON does not name ({sorted(set(tensors) - used)[:3]})")
        return CheckpointData(kind, fmt, payload)
    fmt = legacy_format(raw) if legacy_format is not None and isinstance(raw, dict) else None
    if fmt is None:
        raise ValueError(f"{what}: not {_a(kind)} checkpoint of this project")
    return CheckpointData(kind, fmt, raw, legacy=True)
