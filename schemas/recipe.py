"""Dataset recipes: what a build makes (DESIGN §5), as typed dataclasses with validation.

A recipe is hand-written YAML. :func:`Recipe.from_dict` checks every field and raises
:class:`~schemas.errors.RecipeError` naming the first bad one (``sources[1].path``), so a bad recipe is
refused before any work starts. Relative paths are resolved against the recipe's folder; a
location with a scheme (``s3://bucket/prefix?endpoint_override=...``, ``gs://...``) is kept as the
string it is (a store URI: :mod:`pipeline.shards.files`), its existence checked where it is read.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .checks import ChecksSpec
from .errors import RecipeError
from .fields import check_keys as _check_keys
from .fields import parse_float as _float

SOURCE_KINDS = ("synthetic", "joints_npz", "interact", "omomo")
OBJECT_KINDS = ("synthetic", "mesh_folder")
SPLIT_MODES = ("sequence", "object", "category")
MESH_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254}


def _int(where: str, value: Any, minimum: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise RecipeError(where, f"must be an integer, got {value!r}")
    if value < minimum:
        raise RecipeError(where, f"must be >= {minimum}, got {value}")
    return value


def _choice(where: str, value: Any, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise RecipeError(where, f"must be one of {list(choices)}, got {value!r}")
    return value


def is_uri(value: str | Path) -> bool:
    """Whether a location names a store (``scheme://...``) rather than a local path; ``file://``
    is a local path."""
    text = str(value)
    return "://" in text and not text.lower().startswith("file://")


def location(value: str | Path, base: Path | None = None) -> str | Path:
    """A store URI as it is; a local path (``file://`` or plain) resolved against ``base``."""
    text = str(value)
    if is_uri(text):
        return text
    if text.lower().startswith("file://"):
        text = text[len("file://"):]
    path = Path(text)
    return (path if path.is_absolute() or base is None else base / path).resolve()


def _path(where: str, value: Any, base: Path, must_exist: bool = True) -> Path | str:
    if not isinstance(value, str) or not value:
        raise RecipeError(where, f"must be a path string, got {value!r}")
    path = location(value, base)
    if isinstance(path, str):
        return path  # a store URI: checked where it is read
    if must_exist and not path.exists():
        raise RecipeError(where, f"path does not exist: {path}")
    return path


@dataclass(frozen=True)
class CaptureNoise:
    """Capture noise a synthetic source adds to its procedural sequences (``sources[i].capture_noise``,
    applied by :mod:`pipeline.synthetic.noise`): ``true`` takes these defaults, a mapping overrides
    some of them, ``false`` or absent adds none (the sequences are exactly the procedural ones).

    hand_depth: [min, max] metres: finger joints in contact with the object end this far inside its
    surface, a depth drawn per contact episode (``false``: hands left alone). jitter: metres, the std
    of each joint coordinate's marker noise, low-pass filtered by a Gaussian of ``jitter_frames``
    frames (0: white). foot_slide: metres per second a planted foot drifts. seed: another draw of
    the same noise. Every bone keeps its length; the object's motion is unchanged.
    """

    hand_depth: tuple[float, float] | None = (0.0, 0.008)
    jitter: float = 0.003
    jitter_frames: float = 2.0
    foot_slide: float = 0.05
    seed: int = 0

    FIELDS = ("hand_depth", "jitter", "jitter_frames", "foot_slide", "seed")

    @staticmethod
    def from_raw(where: str, raw: Any) -> "CaptureNoise | None":
        """None (no noise) for ``false``/None, the defaults for ``true``, else a validated mapping."""
        if raw is None or raw is False:
            return None
        if raw is True:
            return CaptureNoise()
        if not isinstance(raw, dict):
            raise RecipeError(where, f"must be true, false or a mapping of settings, got {raw!r}")
        _check_keys(where, raw, set(CaptureNoise.FIELDS))
        d = CaptureNoise()
        hd = raw.get("hand_depth", d.hand_depth)
        hand = None
        if hd is not None and hd is not False:
            if not isinstance(hd, (list, tuple)) or len(hd) != 2:
                raise RecipeError(f"{where}.hand_depth", f"must be [min, max] metres or false, got {hd!r}")
            lo = _float(f"{where}.hand_depth[0]", hd[0], 0.0, 0.03)
            hi = _float(f"{where}.hand_depth[1]", hd[1], 0.0, 0.03)
            if lo > hi:
                raise RecipeError(f"{where}.hand_depth", f"min {lo} exceeds max {hi}")
            hand = (lo, hi)
        return CaptureNoise(
            hand,
            _float(f"{where}.jitter", raw.get("jitter", d.jitter), 0.0, 0.05),
            _float(f"{where}.jitter_frames", raw.get("jitter_frames", d.jitter_frames), 0.0, 30.0),
            _float(f"{where}.foot_slide", raw.get("foot_slide", d.foot_slide), 0.0, 1.0),
            _int(f"{where}.seed", raw.get("seed", d.seed)),
        )


@dataclass(frozen=True)
class SourceSpec:
    """One sequence source.

    kind: ``synthetic`` (embedded procedural data), ``joints_npz`` (folder of the README's npz
    interchange files), ``interact`` (InterAct layout, FACTS §7) or ``omomo`` (OMOMO/CHOIS pickle).

    up_axis: which world axis is up in the source's files, "y", "z" or "auto" (found from each
    sequence's motion). Defaults: interact "y", omomo "z", joints_npz None (each file's own
    ``up_axis`` entry, which a given setting overrides); a synthetic source takes none.
    """

    UP_AXES = ("y", "z", "auto")
    DEFAULT_UP_AXIS = {"interact": "y", "omomo": "z"}

    kind: str
    path: Path | str | None = None  # folder or file (a local path, or a store URI); not used by ``synthetic``
    num_sequences: int = 0  # synthetic: how many to generate
    seed: int = 0  # synthetic: generator seed
    smplh_dir: Path | str | None = None  # interact/omomo: folder of SMPL-H model files, used only when given
    name: str = ""  # dataset name written to each row; defaults to the kind
    mesh_dir: Path | str | None = None  # omomo: folder of the object meshes
    up_axis: str | None = field(default=None, metadata={"omit_if_none": True})  # "y", "z", "auto"; None: the kind's default
    # synthetic: capture noise added to the procedural motion; None (the default) adds none and is
    # left out of the recipe's content, so recipes without it keep their hash
    capture_noise: CaptureNoise | None = field(default=None, metadata={"omit_if_none": True})

    def __post_init__(self):
        if self.up_axis is None and self.kind in self.DEFAULT_UP_AXIS:
            object.__setattr__(self, "up_axis", self.DEFAULT_UP_AXIS[self.kind])

    @staticmethod
    def from_dict(where: str, raw: dict, base: Path) -> "SourceSpec":
        _check_keys(where, raw, {"kind", "path", "num_sequences", "seed", "smplh_dir", "name", "mesh_dir",
                                 "up_axis", "capture_noise"})
        kind = _choice(f"{where}.kind", raw.get("kind"), SOURCE_KINDS)
        if kind == "synthetic":
            if "path" in raw:
                raise RecipeError(f"{where}.path", "a synthetic source takes no path")
            if "up_axis" in raw:
                raise RecipeError(f"{where}.up_axis", "a synthetic source takes no up_axis (its motion is made y-up)")
            num = _int(f"{where}.num_sequences", raw.get("num_sequences", 0), minimum=1)
            return SourceSpec(kind, None, num, _int(f"{where}.seed", raw.get("seed", 0)),
                              None, raw.get("name", "synthetic"),
                              capture_noise=CaptureNoise.from_raw(f"{where}.capture_noise", raw.get("capture_noise")))
        if raw.get("capture_noise") not in (None, False):
            raise RecipeError(f"{where}.capture_noise", "only a synthetic source takes capture_noise "
                              "(it adds capture noise to procedural motion)")
        if "path" not in raw:
            raise RecipeError(f"{where}.path", f"a {kind} source needs a path")
        smplh = raw.get("smplh_dir")
        mesh_dir = raw.get("mesh_dir")
        if kind == "omomo" and mesh_dir is None:
            raise RecipeError(f"{where}.mesh_dir", "an omomo source needs the folder of its object meshes")
        up = raw.get("up_axis")
        if up is not None:
            _choice(f"{where}.up_axis", up, SourceSpec.UP_AXES)
        return SourceSpec(
            kind,
            _path(f"{where}.path", raw["path"], base),
            0,
            0,
            _path(f"{where}.smplh_dir", smplh, base) if smplh is not None else None,
            raw.get("name", kind),
            _path(f"{where}.mesh_dir", mesh_dir, base) if mesh_dir is not None else None,
            up,
        )


@dataclass(frozen=True)
class ObjectSpec:
    """One object library: the embedded procedural one or a folder of meshes."""

    kind: str
    path: Path | str | None = None  # mesh_folder: a local folder or a store URI
    instances_per_category: int = 0  # synthetic
    seed: int = 0  # synthetic
    categories: tuple[str, ...] = ()  # synthetic: which families; empty = all
    unit: str = "m"  # mesh_folder: unit of the files
    category_map: Path | str | None = None  # mesh_folder: optional YAML/JSON {file stem or path: category}
    # mesh_folder: the axis the library's meshes call up: "y" (stored as they are), "z" (turned
    # y-up when read), "auto" (from each mesh's stable poses: pipeline.sources.meshes.turn_y_up); None: "y".
    # Only the stored frame depends on it: the quality gate and the placement do not.
    up_axis: str | None = field(default=None, metadata={"omit_if_none": True})

    @staticmethod
    def from_dict(where: str, raw: dict, base: Path, known_categories: tuple[str, ...]) -> "ObjectSpec":
        _check_keys(where, raw, {"kind", "path", "instances_per_category", "seed", "categories",
                                 "unit", "category_map", "up_axis"})
        kind = _choice(f"{where}.kind", raw.get("kind"), OBJECT_KINDS)
        if kind == "synthetic":
            cats = tuple(raw.get("categories", ()))
            for i, c in enumerate(cats):
                _choice(f"{where}.categories[{i}]", c, known_categories)
            return ObjectSpec(kind, None,
                              _int(f"{where}.instances_per_category",
                                   raw.get("instances_per_category", 10), minimum=1),
                              _int(f"{where}.seed", raw.get("seed", 0)), cats)
        if "path" not in raw:
            raise RecipeError(f"{where}.path", "a mesh_folder library needs a path")
        unit = raw.get("unit", "m")
        _choice(f"{where}.unit", unit, tuple(MESH_UNITS))
        cmap = raw.get("category_map")
        up = raw.get("up_axis")
        if up is not None:
            _choice(f"{where}.up_axis", up, ("y", "z", "auto"))
        return ObjectSpec(kind, _path(f"{where}.path", raw["path"], base), unit=unit,
                          category_map=_path(f"{where}.category_map", cmap, base) if cmap else None,
                          up_axis=up)


@dataclass(frozen=True)
class SplitSpec:
    """How sequences are split. ``by``: sequence (main protocol), object or category (unseen)."""

    by: str = "sequence"
    val_fraction: float = 0.0
    test_fraction: float = 0.2
    held_out: tuple[str, ...] = ()  # object ids/names or categories forced into test (by object/category)

    @staticmethod
    def from_dict(where: str, raw: dict) -> "SplitSpec":
        _check_keys(where, raw, {"by", "val_fraction", "test_fraction", "held_out"})
        spec = SplitSpec(
            _choice(f"{where}.by", raw.get("by", "sequence"), SPLIT_MODES),
            _float(f"{where}.val_fraction", raw.get("val_fraction", 0.0), 0.0, 1.0),
            _float(f"{where}.test_fraction", raw.get("test_fraction", 0.2), 0.0, 1.0),
            tuple(raw.get("held_out", ())),
        )
        if spec.val_fraction + spec.test_fraction >= 1.0:
            raise RecipeError(f"{where}.test_fraction", "val_fraction + test_fraction must be < 1")
        return spec


@dataclass(frozen=True)
class QualitySpec:
    """Quality-gate thresholds (metres unless stated). An item failing any of them is rejected.

    ``max_penetration_increase`` compares an augmented item with its source sequence, so a source
    that already penetrates a little does not reject every augmentation of it."""

    max_penetration: float = 0.02
    max_penetration_increase: float = 0.005
    max_floating: float = 0.05  # fraction of frames
    min_ch_f1: float = 0.9
    max_contact_distance_error: float = 0.02
    max_bone_length_error: float = 0.001
    max_foot_skating: float = 0.2  # fraction of ground-contact frames
    # the resolution-independent body collision (pipeline.metrics.body_penetration, m^3 of overlap
    # of the body proxy without the hands) may exceed the source's by at most this fraction of the
    # source's plus body_penetration_slack (m^3; the capsule proxy overlaps a seat or a carried box
    # by tens to hundreds of cm^3 in plausible motion, so the gate is relative to the source)
    max_body_penetration_increase: float = 1.0
    body_penetration_slack: float = 5e-5
    # fraction of the frames where the object rests unheld on the ground with its centre of mass
    # off its support (pipeline.metrics.implausible_rest): convention-free, any library's axes
    max_implausible_rest: float = 0.1
    # which resting poses are plausible: "stable" -- any pose the target can be left in (centre of
    # mass over its support with min_tipping_angle degrees of tilt to spare, not on a side it
    # rolls off); "as_source" -- also the pose the source's maps to through the correspondence, or
    # one alike. The pose change is measured either way (quality column rest_pose_changed).
    rest_pose: str = "stable"
    min_tipping_angle: float = 5.0
    # degrees between the source's and the augmented object's mesh +y axes, as lines: meaningful only
    # when every library stores its meshes y up; 90 (the default) turns it off
    max_tilt: float = 90.0

    # field -> (low, high) of its allowed range
    RANGES = {"max_penetration": (0.0, 1.0), "max_penetration_increase": (0.0, 1.0),
              "max_floating": (0.0, 1.0), "min_ch_f1": (0.0, 1.0), "max_contact_distance_error": (0.0, 1.0),
              "max_bone_length_error": (0.0, 0.1), "max_foot_skating": (0.0, 1.0),
              "max_body_penetration_increase": (0.0, 100.0), "body_penetration_slack": (0.0, 1.0),
              "max_implausible_rest": (0.0, 1.0), "min_tipping_angle": (0.0, 45.0),
              "max_tilt": (0.0, 90.0)}
    REST_POSES = ("stable", "as_source")

    @staticmethod
    def from_dict(where: str, raw: dict) -> "QualitySpec":
        names = {f.name for f in dataclasses.fields(QualitySpec)}
        _check_keys(where, raw, names)
        d = QualitySpec()
        rest_pose = raw.get("rest_pose", d.rest_pose)
        if rest_pose not in QualitySpec.REST_POSES:
            raise RecipeError(f"{where}.rest_pose", f"must be one of {', '.join(QualitySpec.REST_POSES)}, got {rest_pose!r}")
        return QualitySpec(**{name: _float(f"{where}.{name}", raw.get(name, getattr(d, name)), lo, hi)
                              for name, (lo, hi) in QualitySpec.RANGES.items()}, rest_pose=rest_pose)


@dataclass(frozen=True)
class ShardSpec:
    """Shard layout: roll over to a new file after about ``target_bytes``."""

    target_bytes: int = 128 * 1024 * 1024
    row_group_rows: int = 64

    @staticmethod
    def from_dict(where: str, raw: dict) -> "ShardSpec":
        _check_keys(where, raw, {"target_bytes", "row_group_rows"})
        return ShardSpec(
            _int(f"{where}.target_bytes", raw.get("target_bytes", ShardSpec.target_bytes), minimum=1024),
            _int(f"{where}.row_group_rows", raw.get("row_group_rows", ShardSpec.row_group_rows), minimum=1),
        )


DEFAULT_SIZE_RATIO = {"default": (0.5, 2.0)}


def _size_ratio(raw: Any) -> dict[str, tuple[float, float]]:
    """``size_ratio``: {category or "default": [low, high]} with 0 < low <= 1 <= high."""
    if raw is None:
        return dict(DEFAULT_SIZE_RATIO)
    if not isinstance(raw, dict):
        raise RecipeError("size_ratio", "must map a source category (or default) to [low, high]")
    out = dict(DEFAULT_SIZE_RATIO)
    for cat, pair in raw.items():
        where = f"size_ratio.{cat}"
        if not isinstance(pair, list) or len(pair) != 2:
            raise RecipeError(where, f"must be [low, high], got {pair!r}")
        lo, hi = _float(f"{where}[0]", pair[0], 1e-6, 1.0), _float(f"{where}[1]", pair[1], 1.0, 1e6)
        out[str(cat)] = (lo, hi)
    return out


@dataclass(frozen=True)
class Recipe:
    """A whole dataset recipe. ``path`` is the YAML file it came from (None when built in code)."""

    name: str
    output: Path | str  # a local folder, or a store URI
    sources: tuple[SourceSpec, ...]
    objects: tuple[ObjectSpec, ...]
    seed: int = 0
    # source category -> categories whose objects may replace it in augmentation
    category_map: dict[str, tuple[str, ...]] = field(default_factory=dict)
    targets_per_sequence: int = 0
    # source category (or "default") -> (low, high): a target's bounding-box diagonal over the source
    # object's must lie in this range (the target keeps its real size: a two-hand lift of a 45 cm
    # box is not put onto a 4 cm cube); left out of the content while it is the default
    size_ratio: dict[str, tuple[float, float]] = field(default_factory=lambda: dict(DEFAULT_SIZE_RATIO),
                                                       metadata={"omit_if_default": True})
    split: SplitSpec = SplitSpec()
    quality: QualitySpec = QualitySpec()
    shards: ShardSpec = ShardSpec()
    checks: ChecksSpec = ChecksSpec()
    # settings of later stages, kept verbatim and hashed into work-item keys
    correspondence: dict[str, Any] = field(default_factory=dict)
    retarget: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None

    TOP_LEVEL = {"name", "output", "sources", "objects", "seed", "category_map", "size_ratio",
                 "targets_per_sequence", "split", "quality", "shards", "checks", "correspondence", "retarget"}

    @staticmethod
    def from_dict(raw: dict, base: Path, known_categories: tuple[str, ...],
                  path: Path | None = None) -> "Recipe":
        """Validate ``raw`` (parsed YAML). ``known_categories`` are those the synthetic library makes."""
        _check_keys("", raw, Recipe.TOP_LEVEL)
        name = raw.get("name")
        if not isinstance(name, str) or not name:
            raise RecipeError("name", "must be a non-empty string")
        if "output" not in raw:
            raise RecipeError("output", "missing: where the dataset is written")
        output = _path("output", raw["output"], base, must_exist=False)
        srcs = raw.get("sources")
        if not isinstance(srcs, list) or not srcs:
            raise RecipeError("sources", "must be a non-empty list")
        objs = raw.get("objects", [])
        if not isinstance(objs, list):
            raise RecipeError("objects", "must be a list")
        objects = tuple(ObjectSpec.from_dict(f"objects[{i}]", o, base, known_categories)
                        for i, o in enumerate(objs))
        cmap_raw = raw.get("category_map", {})
        if not isinstance(cmap_raw, dict):
            raise RecipeError("category_map", "must map a category to a list of categories")
        cmap = {}
        for k, v in cmap_raw.items():
            if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
                raise RecipeError(f"category_map.{k}", "must be a list of category names")
            cmap[str(k)] = tuple(v)
        for key in ("correspondence", "retarget"):
            if not isinstance(raw.get(key, {}), dict):
                raise RecipeError(key, "must be a mapping of settings")
        sources = tuple(SourceSpec.from_dict(f"sources[{i}]", s, base) for i, s in enumerate(srcs))
        for i, src in enumerate(sources):
            if src.kind == "synthetic" and not any(o.kind == "synthetic" for o in objects):
                raise RecipeError(f"sources[{i}]", "a synthetic source needs a synthetic library in objects")
        return Recipe(
            name=name,
            output=output,
            sources=sources,
            objects=objects,
            seed=_int("seed", raw.get("seed", 0)),
            category_map=cmap,
            targets_per_sequence=_int("targets_per_sequence", raw.get("targets_per_sequence", 0)),
            size_ratio=_size_ratio(raw.get("size_ratio")),
            split=SplitSpec.from_dict("split", raw.get("split", {})),
            quality=QualitySpec.from_dict("quality", raw.get("quality", {})),
            shards=ShardSpec.from_dict("shards", raw.get("shards", {})),
            checks=ChecksSpec.from_dict("checks", raw.get("checks") or {}),
            correspondence=dict(raw.get("correspondence", {})),
            retarget=dict(raw.get("retarget", {})),
            path=path,
        )

    @staticmethod
    def load(path: str | Path, known_categories: tuple[str, ...]) -> "Recipe":
        """Read and validate a YAML recipe file."""
        import yaml

        path = Path(path).resolve()
        if not path.is_file():
            raise RecipeError("recipe", f"file not found: {path}")
        try:
            raw = yaml.safe_load(path.read_text())
        except yaml.YAMLError as exc:
            raise RecipeError("recipe", f"{path} is not valid YAML: {exc}") from None
        return Recipe.from_dict(raw or {}, path.parent, known_categories, path)

    def size_range(self, category: str) -> tuple[float, float]:
        """(low, high) of a target's size over a source object's of ``category`` (``size_ratio``)."""
        return self.size_ratio.get(category, self.size_ratio["default"])

    def with_output(self, output: str | Path) -> "Recipe":
        """The recipe writing to ``output`` (a store URI as it is, a local path resolved against
        the working directory)."""
        return dataclasses.replace(self, output=location(output))

    def content(self) -> dict:
        """JSON-able content of the recipe that determines the build (not where it is written)."""

        def plain(v):
            if isinstance(v, Path):
                return str(v)
            if isinstance(v, tuple):
                return [plain(x) for x in v]
            if isinstance(v, dict):
                return {k: plain(x) for k, x in sorted(v.items())}
            if dataclasses.is_dataclass(v):
                return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)
                        if not (f.metadata.get("omit_if_none") and getattr(v, f.name) is None)
                        and not (f.metadata.get("omit_if_default") and getattr(v, f.name) == f.default_factory())}
            return v

        d = plain(self)
        d.pop("output")
        d.pop("path")
        return d

    def content_hash(self) -> str:
        text = json.dumps(self.content(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()
