"""Which device a command runs on: ``auto`` (the GPU when torch sees one), ``cpu`` or ``cuda``."""

from __future__ import annotations

import torch

DEVICES = ("auto", "cpu", "cuda")


def pick_device(preference: str, field: str, index: int = 0) -> torch.device:
    """The device ``preference`` names: "auto" is GPU ``index`` when torch sees a GPU and the CPU
    otherwise; "cpu"; "cuda" (GPU ``index``). ValueError naming ``field`` (the option or config
    field it came from) for another value, or for "cuda" where torch sees no GPU."""
    if preference not in DEVICES:
        raise ValueError(f"{field}: must be 'auto', 'cpu' or 'cuda', got {preference!r}")
    cuda = torch.cuda.is_available()
    if preference == "cuda" and not cuda:
        raise ValueError(f"{field}: 'cuda' asked for, but torch sees no GPU")
    return torch.device("cuda", index) if cuda and preference != "cpu" else torch.device("cpu")
