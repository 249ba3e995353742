"""Self-supervised training of a category's canonicaliser, and its checkpoints.

Objective (in the spirit of the Adjoint Rigid Transform network): randomly rotated copies of the
category's instances, once canonicalised, must agree with each other and with a category template
(chamfer distance). The discrete part of the orientation is learnt as a classification over the
cube's 24 rotations with soft labels from the same chamfer distances. Chamfer distance does not
change when a shape is turned by one of its own symmetries, so a symmetric shape's equally good
frames get equal labels: training neither collapses onto one arbitrary frame nor oscillates
between them.
"""

from __future__ import annotations

import hashlib
import json
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch

from ..version import code_version
from .chamfer import chamfer
from .clouds import ObjectCloud, random_rotations
from .frames import cube_rotations, pca_frame
from .model import Canonicaliser, CanonicaliserConfig, rotate_features


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 400
    lr: float = 2e-3
    rotations: int = 2  # random rotations of each instance per step
    points: int = 256  # points per cloud in a training step
    temperature: float = 0.002  # softmin temperature of the flip labels (squared normalised units)
    fit_weight: float = 50.0  # weight of the chamfer terms against the flip cross-entropy
    seed: int = 0
    threads: int = 2  # fixed, so that results do not depend on the machine's core count
    model: CanonicaliserConfig = field(default_factory=CanonicaliserConfig)


FORMAT = 2  # the checkpoint format (pipeline.checkpoints); 1: a nested torch dict, still read


@dataclass
class Checkpoint:
    """A trained canonicaliser with what it was trained on."""

    model: Canonicaliser
    category: str
    object_ids: list[str]
    config: TrainConfig
    code_version: str
    losses: list[float]
    seconds: float
    older: str | None = None  # read from an older format of this project's, named (CheckpointData.describe)

    @property
    def model_id(self) -> str:
        """``corr-`` + 16 hex digits of (category, training objects, settings, code version)."""
        return model_key(self.category, self.object_ids, self.config, self.code_version)

    def to_bytes(self) -> bytes:
        """The checkpoint as the bytes of the project's checkpoint file
        (:func:`pipeline.checkpoints.checkpoint_bytes`, kind ``correspondence``; the same model
        gives the same bytes)."""
        from ..checkpoints import checkpoint_bytes

        return checkpoint_bytes("correspondence", FORMAT, {
            "state_dict": self.model.state_dict(), "category": self.category, "object_ids": self.object_ids,
            "config": asdict(self.config), "code_version": self.code_version, "losses": self.losses,
            "model_id": self.model_id})

    def save(self, path: str | Path) -> None:
        """The checkpoint written whole to ``path`` (:func:`pipeline.shards.files.write_file`)."""
        from ..shards.files import write_file

        write_file(path, self.to_bytes())

    @staticmethod
    def load(path: str | Path) -> "Checkpoint":
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"checkpoint: file not found: {path}")
        return Checkpoint.from_bytes(path.read_bytes(), str(path))

    @staticmethod
    def from_bytes(data: bytes, where: str) -> "Checkpoint":
        """The checkpoint in ``data`` (read with ``weights_only``: tensors and plain values only);
        ValueError naming ``where`` for anything else."""
        from ..checkpoints import read_checkpoint

        found = read_checkpoint(data, "correspondence", f"checkpoint {where}",
                                lambda raw: 1 if {"state_dict", "category", "config"} <= set(raw) else None)
        if found.format not in (1, FORMAT):
            raise ValueError(f"checkpoint {where}: a correspondence checkpoint of format {found.format}; "
                             f"this code reads 1 and {FORMAT}")
        raw = found.payload
        try:
            cfg = dict(raw["config"])
            cfg["model"] = CanonicaliserConfig(**cfg["model"])
            config = TrainConfig(**cfg)
            model = Canonicaliser(config.model)
            model.load_state_dict(raw["state_dict"])
        except Exception as exc:  # noqa: BLE001 -- truncated, another kind of file, another version
            raise ValueError(f"checkpoint {where}: not a correspondence checkpoint "
                             f"({type(exc).__name__}: {str(exc).splitlines()[0][:120]})") from None
        model.eval()
        return Checkpoint(model, raw["category"], list(raw["object_ids"]), config, raw["code_version"],
                          list(raw["losses"]), float(raw.get("seconds", 0.0)),
                          found.describe() if found.legacy else None)


_INIT_LOCK = threading.Lock()


def model_key(category: str, object_ids: list[str], config: TrainConfig, version: str | None = None) -> str:
    """The id a model trained on these inputs gets (known before training): ``corr-`` + 16 hex
    digits of (category, sorted training object ids, settings, code version)."""
    key = json.dumps([category, sorted(object_ids), asdict(config), version or code_version()])
    return "corr-" + hashlib.sha256(key.encode()).hexdigest()[:16]


def train_config_from_dict(raw: dict | None, where: str = "correspondence") -> TrainConfig:
    """A :class:`TrainConfig` from a recipe's ``correspondence`` mapping; ValueError naming the
    bad field (``correspondence.steps``)."""
    raw = dict(raw or {})
    names = {f.name for f in fields(TrainConfig)} - {"model"}
    out = {}
    for k, v in raw.items():
        if k not in names:
            raise ValueError(f"{where}.{k}: unknown setting; expected one of {sorted(names)}")
        d = getattr(TrainConfig, k)
        if isinstance(d, int):
            if isinstance(v, bool) or not isinstance(v, int) or v < (0 if k == "seed" else 1):
                raise ValueError(f"{where}.{k}: must be a positive integer, got {v!r}")
        elif isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v < float("inf"):
            raise ValueError(f"{where}.{k}: must be a finite number > 0, got {v!r}")
        out[k] = type(d)(v)
    return TrainConfig(**out)


def check_training_set(clouds: list[ObjectCloud]) -> str:
    """The category of a valid training set; ValueError otherwise."""
    if len(clouds) < 2:
        raise ValueError(f"clouds: a category needs at least 2 instances to train on, got {len(clouds)}")
    cats = {c.category for c in clouds}
    if len(cats) != 1:
        raise ValueError(f"clouds: instances of one category expected, got {sorted(cats)}")
    for c in clouds:
        if c.points.ndim != 2 or c.points.shape[1] != 3 or len(c.points) < 16:
            raise ValueError(f"clouds[{c.name}]: expected (P, 3) points with P >= 16, got {c.points.shape}")
        pca_frame(c.points)  # raises for a degenerate cloud
    return cats.pop()


def _aligned(c: ObjectCloud, R: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """(len(idx), 6) PCA-aligned features of ``c`` turned by R, the frame taken from the whole cloud
    (as at inference)."""
    full = c.points @ R.T
    F = pca_frame(full)
    return np.concatenate([(full[idx] - full.mean(0)) @ F.T, (c.normals[idx] @ R.T) @ F.T], 1)


def _batch(clouds: list[ObjectCloud], config: TrainConfig, rng: np.random.Generator) -> np.ndarray:
    """(B, points, 6) PCA-aligned features of randomly rotated, randomly subsampled instances."""
    feats = []
    for c in clouds:
        for R in random_rotations(rng, config.rotations):
            idx = rng.choice(len(c.points), size=min(config.points, len(c.points)), replace=False)
            feats.append(_aligned(c, R, idx))
    return np.stack(feats).astype(np.float32)


def build_template(clouds: list[ObjectCloud], points: int) -> torch.Tensor:
    """The category's reference shape (points, 3): every instance in its PCA frame, each turned by
    the cube rotation that best fits the first instance (chamfer), pooled and subsampled."""
    cube = torch.from_numpy(cube_rotations()).float()
    idx = np.linspace(0, len(clouds[0].points) - 1, points).round().astype(int)
    first = torch.from_numpy(_aligned(clouds[0], np.eye(3), idx)[:, :3]).float()
    pooled = [first]
    for c in clouds[1:]:
        x = torch.from_numpy(_aligned(c, np.eye(3), idx)[:, :3]).float()
        cands = x[None] @ cube.transpose(1, 2)  # (24, P, 3)
        best = int(chamfer(cands, first[None].expand(24, -1, -1)).argmin())
        pooled.append(cands[best])
    allp = torch.cat(pooled)
    return allp[torch.linspace(0, len(allp) - 1, points).round().long()]


def flip_targets(model: Canonicaliser, x: torch.Tensor, template: torch.Tensor, temperature: float
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Soft labels (B, 24) over the cube rotations -- softmin of the chamfer distance of each flipped
    cloud to the template, so a symmetric shape's equally good flips share the label -- and the
    best flip's index (B,)."""
    with torch.no_grad():
        B = x.shape[0]
        cands = x[:, None, :, :3] @ model.cube.transpose(1, 2)[None]  # (B, 24, P, 3)
        d = chamfer(cands.reshape(B * 24, -1, 3), template[None].expand(B * 24, -1, -1)).reshape(B, 24)
        return torch.softmax(-(d - d.min(1, keepdim=True).values) / temperature, dim=1), d.argmin(1)


def train_canonicaliser(clouds: list[ObjectCloud], config: TrainConfig = TrainConfig(),
                        progress: Callable[[int, float], None] | None = None) -> Checkpoint:
    """Train the canonicaliser of one category on ``clouds`` (normalised, any orientation).

    Each step turns every instance by random rotations; the flip head learns, by cross-entropy,
    the soft labels of :func:`flip_targets`, and the residual head, given the best flip, minimises
    the chamfer distance of the canonical cloud to the template and to the other canonical clouds.
    """
    category = check_training_set(clouds)
    from ..torch_threads import torch_threads

    with torch_threads(config.threads):
        return _train(clouds, category, config, progress)


def _train(clouds: list[ObjectCloud], category: str, config: TrainConfig,
           progress: Callable[[int, float], None] | None) -> Checkpoint:
    with _INIT_LOCK:  # torch's generator is process-wide: two trainings in two threads must not share it
        torch.manual_seed(config.seed)
        model = Canonicaliser(config.model)
    rng = np.random.default_rng(config.seed)
    template = build_template(clouds, config.points)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, config.steps)
    losses = []
    t0 = time.perf_counter()
    for step in range(config.steps):
        x = torch.from_numpy(_batch(clouds, config, rng))
        soft, best = flip_targets(model, x, template, config.temperature)
        logits = model.flip_logits(x)
        loss_flip = -(soft * torch.log_softmax(logits, dim=1)).sum(1).mean()
        flipped = rotate_features(x, model.cube[best])
        y = flipped[..., :3] @ model.residual(flipped).transpose(1, 2)
        B = len(y)
        loss_fit = chamfer(y, template[None].expand(B, -1, -1)).mean()
        perm = torch.from_numpy(rng.permutation(B))
        loss_agree = chamfer(y, y[perm]).mean()
        loss = loss_flip + config.fit_weight * (loss_fit + loss_agree)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if progress is not None and (step + 1) % 50 == 0:
            progress(step + 1, float(np.mean(losses[-50:])))
    model.eval()
    return Checkpoint(model, category, [c.object_id for c in clouds], config, code_version(), losses,
                      time.perf_counter() - t0)
