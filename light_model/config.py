"""The model side's configuration: a preset with overrides (an unknown field named in one line,
with the fields there are, instead of a TypeError), and the training configuration -- its sections
(optimiser, loss, text, run; the model, data window and noise schedule sections live with their
code), the ``tiny``, ``cpu`` and ``paper`` presets, and the dict round trip a checkpoint stores. Every
section checks its fields in ``__post_init__``, naming the bad one (``optim.lr``)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace


def with_overrides(base, overrides: dict | None, where: str, exclude: tuple[str, ...] = ()):
    """``base`` (a dataclass instance) with ``overrides`` ({field: value}) replaced. ValueError
    naming ``where`` and the unknown fields; the dataclass's own checks (``__post_init__``) run as
    usual. ``exclude``: fields that may not be overridden (set by the code, not the user)."""
    overrides = dict(overrides or {})
    known = {f.name for f in fields(base)} - set(exclude)
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {unknown} (fields: {sorted(known)})")
    try:
        return replace(base, **overrides)
    except TypeError as exc:
        raise ValueError(f"{where}: {exc}") from None


# below with_overrides: model.preset imports it from here (lazily, since this module imports model)
from light_model.data import WindowConfig  # noqa: E402
from light_model.device import DEVICES  # noqa: E402
from light_model.model import PRESETS, ModelConfig  # noqa: E402
from light_model.schedule import ScheduleConfig  # noqa: E402
from light_model.text import PACKAGED  # noqa: E402


def _positive_int(name: str, v) -> None:
    if not isinstance(v, int) or isinstance(v, bool) or v < 1:
        raise ValueError(f"{name}: must be a positive integer, got {v!r}")


@dataclass(frozen=True)
class OptimConfig:
    steps: int = 1500  # where the run stops (the LR schedule does not depend on it)
    batch_size: int = 32  # windows per process and step
    lr: float = 1e-3
    weight_decay: float = 0.0
    warmup_steps: int = 100
    warmup_start: float = 0.05  # the warm-up starts at this fraction of lr
    decay_steps: int = 1500  # the cosine reaches min_lr here
    min_lr: float = 1e-6
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    precision: str = "auto"  # "auto" (bf16 autocast on a GPU, fp32 on the CPU), "fp32", "bf16"
    nonfinite_patience: int = 10  # a step whose gradient is not finite changes no weight; this many in a row stop the run

    def __post_init__(self):
        for name in ("steps", "batch_size", "decay_steps", "nonfinite_patience"):
            _positive_int(f"optim.{name}", getattr(self, name))
        if not isinstance(self.warmup_steps, int) or self.warmup_steps < 0:
            raise ValueError(f"optim.warmup_steps: must be an integer >= 0, got {self.warmup_steps!r}")
        if not self.lr > 0 or not 0 <= self.min_lr <= self.lr:
            raise ValueError(f"optim.lr, optim.min_lr: need lr > 0 and 0 <= min_lr <= lr, got {self.lr}, {self.min_lr}")
        if not 0 < self.warmup_start <= 1:
            raise ValueError(f"optim.warmup_start: must be in (0, 1], got {self.warmup_start!r}")
        if not 0 <= self.ema_decay < 1:
            raise ValueError(f"optim.ema_decay: must be in [0, 1), got {self.ema_decay!r}")
        if not self.grad_clip > 0 or self.weight_decay < 0:
            raise ValueError("optim.grad_clip must be > 0 and optim.weight_decay >= 0")
        if self.precision not in ("auto", "fp32", "bf16"):
            raise ValueError(f"optim.precision: must be 'auto', 'fp32' or 'bf16', got {self.precision!r}")


@dataclass(frozen=True)
class LossConfig:
    weighting: str = "paper"  # or "public" (light_model.train's docstring says what each weighs)
    fs: float = 1.0  # λ_fs
    v: float = 0.02  # λ_v
    cont: float = 0.1  # λ_cont
    reduction: str = "mean"  # of the regularisers' terms: "mean" over them, or "sum" (the paper's formulas)
    text_dropout: float = 0.1
    weight_cap: float = 0.0  # model.prediction "v": the x0-space weight 1 + SNR capped here (0: no cap)
    bone: float = 0.0  # λ_bone of L_bone (light_model.loss.bone_error), added in either weighting; 0: off
    offsets: float = 0.0  # λ_off of L_off (light_model.loss.offset_error), added in either weighting; 0: off
    pen: float = 0.0  # λ_pen of L_pen (light_model.loss.penetration_error), added in either weighting; 0: off
    pen_pose: str = "truth"  # L_pen places the object by the true pose ("truth": the body moves) or "predicted" (both move)

    def __post_init__(self):
        if not self.weight_cap >= 0:
            raise ValueError(f"loss.weight_cap: must be >= 0 (0: no cap), got {self.weight_cap!r}")
        if self.weighting not in ("paper", "public"):
            raise ValueError(f"loss.weighting: must be 'paper' or 'public', got {self.weighting!r}")
        if self.pen_pose not in ("truth", "predicted"):
            raise ValueError(f"loss.pen_pose: must be 'truth' or 'predicted', got {self.pen_pose!r}")
        if self.reduction not in ("mean", "sum"):
            raise ValueError(f"loss.reduction: must be 'mean' or 'sum', got {self.reduction!r}")
        if min(self.fs, self.v, self.cont, self.bone, self.offsets, self.pen) < 0:
            raise ValueError("loss.fs, loss.v, loss.cont, loss.bone, loss.offsets, loss.pen: weights must be >= 0")
        if not 0 <= self.text_dropout < 1:
            raise ValueError(f"loss.text_dropout: must be in [0, 1), got {self.text_dropout!r}")


@dataclass(frozen=True)
class TextConfig:
    encoder: str = PACKAGED  # "minilm" (packaged) or a local Hugging Face model folder (DistilBERT)
    max_tokens: int = 64


@dataclass(frozen=True)
class RunConfig:
    """What to log and keep; none of it changes the weights."""

    log_every: int = 10
    val_every: int = 100
    val_windows: int = 64  # fixed validation windows (the first of the validation split's plan)
    val_levels: tuple[int, ...] = (50, 250, 450)  # every modality at each of these levels
    val_split: str = "auto"  # "auto": val if it has rows, else test; or a split name; "none"
    ckpt_every: int = 250
    keep: int = 3  # checkpoints kept: checkpoint.pt (the newest) and checkpoint-<step>.pt before it
    workers: int = 0  # DataLoader worker processes
    device: str = "auto"  # "auto" (the rank's GPU when there is one), "cpu", "cuda"

    def __post_init__(self):
        for name in ("log_every", "val_every", "val_windows", "ckpt_every", "keep"):
            _positive_int(f"run.{name}", getattr(self, name))
        if not isinstance(self.workers, int) or self.workers < 0:
            raise ValueError(f"run.workers: must be an integer >= 0, got {self.workers!r}")
        if self.device not in DEVICES:
            raise ValueError(f"run.device: must be 'auto', 'cpu' or 'cuda', got {self.device!r}")


@dataclass(frozen=True)
class TrainConfig:
    preset: str = "tiny"
    seed: int = 0  # noise levels, noise, text dropout, dropout (the data order has data.seed)
    model: ModelConfig = field(default_factory=lambda: PRESETS["tiny"])
    data: WindowConfig = WindowConfig(length=120)
    schedule: ScheduleConfig = ScheduleConfig()
    optim: OptimConfig = OptimConfig()
    loss: LossConfig = LossConfig()
    text: TextConfig = TextConfig()
    run: RunConfig = RunConfig()

    def to_dict(self) -> dict:
        d = asdict(self)
        d["data"].pop("rank"), d["data"].pop("world_size")  # set per process at run time
        return d

    def weights_dict(self) -> dict:
        """The settings that decide the weights: all but where the run stops and the run section."""
        d = self.to_dict()
        d.pop("run"), d["optim"].pop("steps")
        return d


_SECTIONS = {"model": ModelConfig, "data": WindowConfig, "schedule": ScheduleConfig, "optim": OptimConfig,
             "loss": LossConfig, "text": TextConfig, "run": RunConfig}

TRAIN_PRESETS = {
    # learns on 2 CPU cores in minutes (demo sequences are 130-269 frames: 120-frame windows)
    "tiny": TrainConfig(),
    # the tiny model with the recipe that makes its samples plausible on 2 CPU cores (README,
    # "A CPU-sized model"): canonical windows, the bone term, the paper's velocity and foot terms
    # weighted up, 3,000 steps (23 minutes on 2 cores on the demo)
    "cpu": TrainConfig(
        preset="cpu", data=WindowConfig(length=120, frame="canonical"),
        optim=OptimConfig(steps=3000, decay_steps=3000), loss=LossConfig(bone=30.0, v=1.0, fs=20.0)),
    # the paper's model and the public code's recipe (FACTS §5), for GPUs
    "paper": TrainConfig(
        preset="paper", model=PRESETS["paper"], data=WindowConfig(length=300),
        optim=OptimConfig(steps=350_000, batch_size=64, lr=1e-4, warmup_steps=2500, decay_steps=350_000,
                          ema_decay=0.9999),
        run=RunConfig(log_every=50, val_every=5000, val_windows=256, ckpt_every=5000)),
}


def train_config(preset: str = "tiny", overrides: dict | None = None) -> TrainConfig:
    """A preset (``tiny`` | ``cpu`` | ``paper``) with ``overrides`` ({section: {field: value}} as in a YAML
    config; ``seed`` at the top). ValueError naming an unknown section or field."""
    if preset not in TRAIN_PRESETS:
        raise ValueError(f"preset: must be one of {sorted(TRAIN_PRESETS)}, got {preset!r}")
    cfg = TRAIN_PRESETS[preset]
    overrides = dict(overrides or {})
    if "preset" in overrides and overrides.pop("preset") != preset:
        raise ValueError(f"preset: the config names another preset than {preset!r}")
    top = {}
    for key, value in overrides.items():
        if key == "seed":
            top["seed"] = value
            continue
        if key not in _SECTIONS:
            raise ValueError(f"config: unknown section {key!r} (sections: seed, {', '.join(_SECTIONS)})")
        if not isinstance(value, dict):
            raise ValueError(f"config.{key}: expected a mapping of fields")
        value = {k: tuple(v) if isinstance(v, list) else v for k, v in value.items()}
        top[key] = with_overrides(getattr(cfg, key), value, f"config.{key}",
                                  exclude=("rank", "world_size") if key == "data" else ())
    if "seed" in top and (not isinstance(top["seed"], int) or isinstance(top["seed"], bool)):
        raise ValueError(f"seed: must be an integer, got {top['seed']!r}")
    return replace(cfg, **top)


def config_from_dict(d: dict) -> TrainConfig:
    """The inverse of :meth:`TrainConfig.to_dict`."""
    d = dict(d)
    return train_config(d.pop("preset", "tiny"), d)


def config_differences(a: dict, b: dict, prefix: str = "") -> list[str]:
    """``section.field: a != b`` for every leaf where two config dicts differ."""
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += config_differences(va, vb, f"{prefix}{k}.")
        elif (list(va) if isinstance(va, (list, tuple)) else va) != (list(vb) if isinstance(vb, (list, tuple)) else vb):
            out.append(f"{prefix}{k}: {va!r} != {vb!r}")
    return out
