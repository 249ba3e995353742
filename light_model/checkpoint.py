"""A training run's checkpoints: one format, written atomically, loaded without running code.

A run folder keeps ``run.keep`` checkpoints: ``checkpoint.pt`` (the newest) and
``checkpoint-<step>.pt`` before it, so a bad late save does not replace the only copy; ``--resume``
takes the newest one that loads (:func:`newest_checkpoint`). A checkpoint is a file of the project's
one format (:mod:`pipeline.checkpoints`): a JSON header (kind ``run``, format, step, config, the
dataset's location, lock sha256 and normalisation, the text encoder, code and torch versions, the
sampler states, the optimiser's and LR schedule's settings) and the tensors (weights, EMA, the
optimiser's moments), read with
``torch.load(weights_only=True)``: a pickle that would run code is refused. Runs saved before that
format (a torch dict of format 1) still load, named as such. :func:`load_run` is what sampling,
generation, evaluation and the ablation need of a run, without the trainer.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from light_model.config import TrainConfig, config_from_dict
from light_model.data import Normaliser
from light_model.model import DiffusionForcingTransformer
from light_model.schedule import NoiseSchedule
from pipeline.checkpoints import CheckpointData, checkpoint_bytes, read_checkpoint
from pipeline.shards.files import write_file

CHECKPOINT = "checkpoint.pt"
CHECKPOINT_FORMAT = 2  # 1: a nested torch dict (before the JSON header), still read


def write_checkpoint(run_dir: str | os.PathLike, ckpt: dict, keep: int, previous_step: int | None) -> None:
    """Write ``ckpt`` (a dict of tensors and plain values with ``step``) as the run's
    ``checkpoint.pt`` (:func:`pipeline.checkpoints.checkpoint_bytes`), atomically. The good
    newest copy of step ``previous_step`` (None: there is none, or it is damaged) becomes
    ``checkpoint-<step>.pt`` when ``keep`` > 1; of the older copies the newest ``keep`` stay."""
    d = Path(run_dir)
    data = checkpoint_bytes("run", CHECKPOINT_FORMAT, ckpt)  # in memory first: a failure here leaves every file as it was
    newest = d / CHECKPOINT
    if previous_step is not None and previous_step != ckpt["step"] and keep > 1 and newest.is_file():
        os.replace(newest, d / f"checkpoint-{previous_step:08d}.pt")  # the one before stays, named by its step
    write_file(newest, data)
    for old in kept_checkpoints(d)[keep:]:
        old.unlink(missing_ok=True)


def kept_checkpoints(run_dir: str | os.PathLike) -> list[Path]:
    """The checkpoints of a run, newest first: ``checkpoint.pt``, then ``checkpoint-<step>.pt``
    by step, descending (``run.keep`` of them are kept)."""
    d = Path(run_dir)
    older = sorted(d.glob("checkpoint-*.pt"), key=lambda p: p.stem.split("-", 1)[1], reverse=True)
    return ([d / CHECKPOINT] if (d / CHECKPOINT).is_file() else []) + [p for p in older if p.stem[11:].isdigit()]


def newest_checkpoint(run_dir: str | os.PathLike, say: Callable[[str], None] | None = None) -> tuple[Path, dict]:
    """The newest of a run's kept checkpoints that loads, and its path (a damaged newer copy is
    passed over, and named to ``say`` when given). ValueError when there is none, or none loads."""
    paths = kept_checkpoints(run_dir)
    if not paths:
        raise ValueError(f"--resume: no {CHECKPOINT} in {run_dir}")
    problems = []
    for p in paths:
        try:
            ckpt = load_checkpoint(p)
        except ValueError as exc:
            problems.append(str(exc))
            continue
        for problem in problems if say is not None else ():
            say(f"--resume: passed over {problem}")
        return p, ckpt
    raise ValueError(f"--resume: no checkpoint of {run_dir} loads ({problems[0]})")


def read_run_checkpoint(path: str | os.PathLike, raw: bytes | None = None) -> CheckpointData:
    """The run checkpoint in file ``path`` (or ``raw``, that file's bytes already read), with its
    format (ValueError when it is not one, and without running anything when its pickle would:
    :func:`pipeline.checkpoints.read_checkpoint`)."""
    data = read_checkpoint(path if raw is None else raw, "run", f"checkpoint {path}", _legacy_format)
    if data.format not in (1, CHECKPOINT_FORMAT):
        raise ValueError(f"checkpoint {path}: a run checkpoint of format {data.format}; this code reads 1 and {CHECKPOINT_FORMAT}")
    missing = [k for k in ("step", "model", "ema", "config") if k not in data.payload]
    if missing:
        raise ValueError(f"checkpoint {path}: damaged: a run checkpoint without {missing}")
    return data


def load_checkpoint(path: str | os.PathLike) -> dict:
    """The contents of the run checkpoint ``path`` (:func:`read_run_checkpoint`): step, model, ema,
    optimiser, lr_schedule, samplers, config, dataset, normaliser, text, code_version, torch."""
    return read_run_checkpoint(path).payload


def _legacy_format(raw: dict) -> int | None:
    return 1 if raw.get("format") == 1 and "model" in raw else None


@dataclass
class LoadedRun:
    """A trained run ready to sample: the network (EMA or training weights), its schedule,
    normaliser and training configuration, and what identifies the checkpoint."""

    model: DiffusionForcingTransformer
    schedule: NoiseSchedule
    normaliser: Normaliser
    config: TrainConfig
    path: Path
    sha256: str
    step: int
    weights: str
    dataset: str  # the training dataset's location (where object ids are looked up by default)
    older: str | None = None  # an older format of this project's, named (CheckpointData.describe); None: the current one


def load_run(run_dir: str | os.PathLike, weights: str = "ema", device: str | torch.device = "cpu") -> LoadedRun:
    """The run in ``run_dir`` (a folder with checkpoint.pt, or the file itself). ValueError when it
    is not a checkpoint of this code's format or its configuration does not build."""
    if weights not in ("ema", "model"):
        raise ValueError(f"--weights: must be 'ema' or 'model', got {weights!r}")
    path = Path(run_dir)
    path = path / CHECKPOINT if path.is_dir() else path
    if not path.is_file():
        raise ValueError(f"--ckpt: no checkpoint at {path}")
    raw = path.read_bytes()  # read once: what is loaded is what is hashed
    data = read_run_checkpoint(path, raw)
    ckpt = data.payload
    try:
        config = config_from_dict(ckpt["config"])
        model = DiffusionForcingTransformer(config.model, config.schedule)
        model.load_state_dict(ckpt[weights])
    except (KeyError, RuntimeError, TypeError) as exc:
        raise ValueError(f"checkpoint {path}: incompatible with this code ({type(exc).__name__}: {str(exc)[:200]})") from None
    norm = Normaliser(np.asarray(ckpt["normaliser"]["mean"], np.float32), np.asarray(ckpt["normaliser"]["std"], np.float32),
                      config.data.joints)
    sha = hashlib.sha256(raw).hexdigest()
    return LoadedRun(model.to(device).eval(), NoiseSchedule(config.schedule), norm, config, path, sha,
                     int(ckpt["step"]), weights, str(ckpt["dataset"]["location"]),
                     data.describe() if data.legacy else None)
