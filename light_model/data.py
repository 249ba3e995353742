"""Training windows streamed from a built dataset's verified shards.

Each window is frames of :mod:`light_model.frame`'s layout (195 numbers: body, hand, object),
z-normalised with the dataset's ``stats.json`` (``data.frame: world``), or moved to its canonical
frame and z-normalised with statistics measured on such windows (``canonical``). With ``data.joints:
offsets`` (or ``finger_offsets``) every joint but the root (or every finger joint) is its offset from
its parent, with ``hand_local`` every finger joint its offset from its wrist, with
``root_relative`` also every body joint but the root its offset from the root, the statistics
measured on such windows in either frame.

Streaming: opening a :class:`WindowDataset` reads only the light columns of every sequences shard
(ids, lengths, split, category, kind, acceptance) and the objects' BPS vectors; the per-frame
columns are read one row group at a time when a window needs them, from shards verified against
the lock (sha256 and size) when first opened in a process. An epoch is a deterministic plan from
(seed, epoch): the selected rows grouped by row group, the groups shuffled, then the rows shuffled
within buffers of a few groups, so a worker reads each row group about once per epoch. A window's
position in the plan is the sampler state: resuming at (epoch, position) continues exactly.

Shapes: L window length, 195 frame width, 52 joints.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
import pyarrow.compute as pc
import torch

from light_model.frame import (FRAME, FRAMES_OF_REFERENCE, JOINT_LAYOUTS, JOINTS, facing_transform, frame_features,
                               from_layout, to_layout, transform_frames)
from pipeline.shards.columns import to_fixed, to_frames, to_lists
from pipeline.shards.dataset import Dataset
from pipeline.shards.reader import open_shard, read_shard
from pipeline.skeleton import GENDERS  # the one-hot order of the body-shape vector
from schemas.errors import DatasetError

BETAS = 10  # betas kept in the body-shape vector (FACTS §5: 10 betas + gender one-hot = 13)
STD_FLOOR = 1e-3  # features whose spread is below this are scaled by it (constant features)
_INDEX_COLUMNS = ["sequence_id", "num_frames", "split", "object_category", "object_id", "provenance", "quality"]
_WINDOW_COLUMNS = ["joints", "hand_rot", "obj_rot6d", "obj_trans", "contacts", "foot_contacts", "texts", "betas",
                   "gender", "object_id"]


@dataclass(frozen=True)
class Normaliser:
    """z-normalisation of frames: (x - mean) / std, per feature (195,), of the frames in the joints'
    layout ``joints`` (``positions``: as stored; ``offsets``, ``finger_offsets``, ``hand_local``,
    ``root_relative``: :func:`light_model.frame.to_layout`, applied first by :meth:`normalise` and
    undone last by :meth:`denormalise`)."""

    mean: np.ndarray  # (195,), of the frames in the layout ``joints``
    std: np.ndarray  # (195,), at least STD_FLOOR
    joints: str = "positions"  # a light_model.frame.JOINT_LAYOUTS

    def __post_init__(self):
        if self.joints not in JOINT_LAYOUTS:
            raise ValueError(f"normaliser joints: must be one of {JOINT_LAYOUTS}, got {self.joints!r}")

    @staticmethod
    def from_stats(stats) -> "Normaliser":
        """From a dataset's :class:`schemas.manifest.Stats` (features joints, hand_rot, obj_rot6d,
        obj_trans)."""
        from pipeline.shards.stats import std

        feats = stats.features
        missing = [k for k in ("joints", "hand_rot", "obj_rot6d", "obj_trans") if k not in feats]
        if missing:
            raise DatasetError("stats.json", f"features {missing} missing")
        mean = frame_features(np.array(feats["joints"].mean)[None], np.array(feats["hand_rot"].mean)[None],
                              np.array(feats["obj_rot6d"].mean)[None], np.array(feats["obj_trans"].mean)[None])[0]
        sd = frame_features(std(feats["joints"])[None], std(feats["hand_rot"])[None],
                            std(feats["obj_rot6d"])[None], std(feats["obj_trans"])[None])[0]
        return Normaliser(mean.astype(np.float32), np.maximum(sd, STD_FLOOR).astype(np.float32))

    def _like(self, x):
        """mean and std as x's kind (numpy, or torch in x's dtype and device)."""
        if isinstance(x, np.ndarray):
            return self.mean, self.std
        return torch.as_tensor(self.mean).to(x), torch.as_tensor(self.std).to(x)

    def normalise(self, x):
        """Frames (..., 195) as stored (joint positions) -> the model's (..., 195); numpy or torch."""
        m, s = self._like(x)
        return (to_layout(x, self.joints) - m) / s

    def denormalise(self, x):
        """The inverse of :meth:`normalise`: the model's frames -> frames with joint positions."""
        m, s = self._like(x)
        x = x * s + m
        return from_layout(x, self.joints)


@dataclass(frozen=True)
class WindowConfig:
    length: int = 300  # frames per window (FACTS §5: 300-frame crops)
    split: str | None = "train"  # None: every split
    categories: tuple[str, ...] = ()  # object categories to keep; empty: all
    kinds: str = "source+augmented"  # "source" | "source+augmented" (accepted augmented rows only)
    augmented_share: float | None = None  # share of an epoch's windows from augmented rows; None: as built
    seed: int = 0
    shuffle_groups: int = 4  # row groups whose rows are mixed together in the epoch order
    start: str = "random"  # where a window starts in a longer sequence: "random" (per epoch) or "first" frame
    object_points: int = 256  # surface points of the window's object in its own frame (for the contact loss)
    rank: int = 0  # this process's part of the plan (DDP), of ``world_size`` disjoint parts
    world_size: int = 1
    frame: str = "world"  # "world": as stored; "canonical": each window turned and moved so that its
    #                       first frame's root is on the ground-plane origin facing +z (light_model.frame)
    joints: str = "positions"  # the model's joint columns: "positions" (the paper's), "offsets" (the
    #                            root's position and every other joint's offset from its parent) or
    #                            "finger_offsets" (the 30 finger joints' offsets, the body's positions)
    #                            or "hand_local" (the 30 finger joints from their wrist, the body's positions)
    #                            or "root_relative" (hand_local's fingers, the body's joints from the root)

    def __post_init__(self):
        if not isinstance(self.length, int) or isinstance(self.length, bool) or self.length < 2:
            raise ValueError(f"data.length: must be an integer >= 2, got {self.length!r}")
        if self.kinds not in ("source", "source+augmented"):
            raise ValueError(f"data.kinds: must be 'source' or 'source+augmented', got {self.kinds!r}")
        if self.augmented_share is not None and not 0 <= self.augmented_share < 1:
            raise ValueError(f"data.augmented_share: must be in [0, 1), got {self.augmented_share!r}")
        if self.augmented_share is not None and self.kinds == "source":
            raise ValueError("data.augmented_share: needs kinds 'source+augmented'")
        if self.shuffle_groups < 1:
            raise ValueError(f"data.shuffle_groups: must be >= 1, got {self.shuffle_groups!r}")
        if self.start not in ("random", "first"):
            raise ValueError(f"data.start: must be 'random' or 'first', got {self.start!r}")
        if not isinstance(self.object_points, int) or self.object_points < 1:
            raise ValueError(f"data.object_points: must be a positive integer, got {self.object_points!r}")
        if self.frame not in FRAMES_OF_REFERENCE:
            raise ValueError(f"data.frame: must be one of {FRAMES_OF_REFERENCE}, got {self.frame!r}")
        if self.joints not in JOINT_LAYOUTS:
            raise ValueError(f"data.joints: must be one of {JOINT_LAYOUTS}, got {self.joints!r}")
        if not 0 <= self.rank < self.world_size:
            raise ValueError(f"data.rank: must be in [0, {self.world_size}), got {self.rank!r}")


class NoRowsError(ValueError):
    """No accepted row of a dataset matches a window configuration's kinds, split and categories."""


@dataclass(frozen=True)
class RowRef:
    """Where one eligible sequence row lives."""

    file: int  # index into the lock's sequences files
    group: int  # row group in that file
    row: int  # row within the group
    sequence_id: str
    num_frames: int
    augmented: bool


@dataclass
class _Plan:
    epoch: int
    rows: list[RowRef] = field(default_factory=list)
    starts: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    caption_seeds: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


class WindowDataset(torch.utils.data.Dataset):
    """Fixed-length training windows of a dataset (map-style, indexed by position in the epoch's
    plan). Each item: ``x`` (L, 195) normalised frames, zero after the sequence's end; ``mask``
    (L,) bool, real frames; ``contacts`` (L, 52) bool; ``foot_contacts`` (L, 4) bool (left ankle,
    left foot, right ankle, right foot on the ground: joints 7, 10, 8, 11); ``bps`` (6145,); ``object_points`` (P, 3) surface points of the
    object in its own frame; ``body_shape`` (13,) betas
    and gender one-hot; ``caption`` str (one of the row's texts, drawn per epoch); ``sequence_id``,
    ``start``, ``frames`` (real frames in the window)."""

    def __init__(self, location: str | os.PathLike, config: WindowConfig = WindowConfig(),
                 normaliser: Normaliser | None = None, shorter: bool = False):
        """``normaliser``: the one to use (a validation set takes its training set's; its layout
        must be ``config.joints``); default: from ``stats.json`` for ``frame: world`` with ``joints:
        positions``, else measured on this set's windows. ``shorter``: every selected sequence may
        be shorter than ``config.length`` (each padded, as any shorter one is: a validation set at
        its training set's window); else a window longer than all of them is a configuration error.
        Raises :class:`NoRowsError` when no accepted row is selected."""
        self.location = str(location)
        self.config = config
        ds = Dataset.open(self.location)
        if ds.stats is None:
            raise DatasetError("stats.json", f"missing in {self.location}: a dataset needs its statistics to train on")
        if ds.stats.lock_sha256 != ds.lock_sha256:
            raise DatasetError("stats.json", "stale: written for another lock (the build was interrupted while committing)")
        self.lock_sha256 = ds.lock_sha256
        self._files = ds.files("sequences")
        self.rows = self._index(ds, shorter)
        self.bps, self.points = self._objects(ds)
        self._plan: _Plan | None = None
        self._open: dict[int, object] = {}
        self._groups: OrderedDict[tuple[int, int], dict] = OrderedDict()
        self._pid = os.getpid()
        if normaliser is not None:
            if normaliser.joints != config.joints:
                raise ValueError(f"data.joints: {config.joints!r}, but the normaliser given is of {normaliser.joints!r}")
            self.normaliser = normaliser
        elif config.frame == "world" and config.joints == "positions":
            self.normaliser = Normaliser.from_stats(ds.stats)
        else:
            self.normaliser = self._window_normaliser()

    def _window(self, frames: np.ndarray, start: int) -> np.ndarray:
        """The raw frames (n, 195) of the window at ``start``, in the configured frame of reference."""
        x = frames[start:start + self.config.length]
        if self.config.frame == "canonical":
            x = transform_frames(x, *facing_transform(x[0, JOINTS].reshape(52, 3)))
        return x

    def _window_normaliser(self, max_rows: int = 2000, joints: str | None = None) -> Normaliser:
        """Per-feature mean and spread of this set's windows (in the configured frame of reference and
        the joints' layout ``joints``, default the configured one), from windows every half length of
        up to ``max_rows`` rows (evenly spaced), each row group read once."""
        L, joints = self.config.length, joints or self.config.joints
        rows = self.rows[::max(1, -(-len(self.rows) // max_rows))]
        total, sq, n = np.zeros(FRAME), np.zeros(FRAME), 0
        for ref in sorted(rows, key=lambda r: (r.file, r.group, r.row)):
            frames = self._group(ref.file, ref.group)["frames"][ref.row]
            for s in range(0, max(1, ref.num_frames - L + 1), max(1, L // 2)):
                w = self._window(frames, s).astype(np.float64)
                w = to_layout(w, joints)
                total, sq, n = total + w.sum(0), sq + (w * w).sum(0), n + len(w)
        mean = total / n
        sd = np.sqrt(np.maximum(sq / n - mean * mean, 0.0))
        return Normaliser(mean.astype(np.float32), np.maximum(sd, STD_FLOOR).astype(np.float32), joints)

    def bone_vector_spread(self) -> np.ndarray:
        """(51, 3) float32, metres: the spread (standard deviation, at least STD_FLOOR) of each bone
        vector's coordinates, p_child - p_parent in :data:`pipeline.skeleton.BONES`' order, over this
        set's windows in the configured frame of reference (``loss.offsets`` scales by it)."""
        std = self._window_normaliser(joints="offsets").std
        return std[JOINTS].reshape(52, 3)[1:].copy()  # row j - 1: joint j's offset from its parent, bone j - 1

    # ------------------------------------------------------------------ index

    def _index(self, ds: Dataset, shorter: bool) -> list[RowRef]:
        cfg = self.config
        rows: list[RowRef] = []
        for f, entry in enumerate(self._files):
            pf = open_shard(ds.fs, ds.root, entry)
            t = pf.read(columns=_INDEX_COLUMNS)
            kind = pc.struct_field(t.column("provenance"), "kind").to_pylist()
            accepted = pc.struct_field(t.column("quality"), "accepted").to_pylist()
            ids, frames = t.column("sequence_id").to_pylist(), t.column("num_frames").to_pylist()
            split, cat = t.column("split").to_pylist(), t.column("object_category").to_pylist()
            sizes = [pf.metadata.row_group(g).num_rows for g in range(pf.metadata.num_row_groups)]
            group_of = np.repeat(np.arange(len(sizes)), sizes)
            first = np.concatenate([[0], np.cumsum(sizes)])
            for i in range(t.num_rows):
                wanted_kind = kind[i] == "source" or (kind[i] == "augmented" and cfg.kinds == "source+augmented")
                if not (accepted[i] and wanted_kind):
                    continue  # rejected rows (and generated ones) are never training data
                if cfg.split is not None and split[i] != cfg.split:
                    continue
                if cfg.categories and cat[i] not in cfg.categories:
                    continue
                g = int(group_of[i])
                rows.append(RowRef(f, g, i - int(first[g]), ids[i], int(frames[i]), kind[i] == "augmented"))
        if not rows:
            raise NoRowsError(f"data: no accepted {cfg.kinds} rows in {self.location} with split {cfg.split!r}"
                             + (f" and categories {list(cfg.categories)}" if cfg.categories else ""))
        longest = max(r.num_frames for r in rows)
        if cfg.length > longest and not shorter:
            raise ValueError(f"data.length: {cfg.length} frames is longer than every selected sequence "
                             f"(the longest has {longest}; give a window of at most {longest} frames, "
                             f"e.g. --config with data: {{length: {longest}}})")
        return rows

    def _objects(self, ds: Dataset) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """Per object id: the BPS vector (6145,) and the first ``object_points`` of its area-uniform
        surface samples (P, 3), a uniform subsample (the samples are stored in random order)."""
        bps, points = {}, {}
        P = self.config.object_points
        for entry in ds.files("objects"):
            t = read_shard(ds.fs, ds.root, entry, columns=["object_id", "bps", "surface_points"])
            for oid, v, pts in zip(t.column("object_id").to_pylist(), to_fixed(t.column("bps"), 6145),
                                   to_frames(t.column("surface_points"), 3)):
                bps[oid] = v.astype(np.float32)
                if len(pts) < P:
                    raise DatasetError("objects", f"object {oid!r} has {len(pts)} surface points, "
                                       f"fewer than data.object_points = {P}")
                points[oid] = np.array(pts[:P], dtype=np.float32)  # a writable copy
        return bps, points

    def captions(self) -> list[str]:
        """Every distinct caption of the selected rows, sorted (to encode them once, in a fixed order)."""
        ds = Dataset.open(self.location)
        wanted: dict[int, set[str]] = {}
        for r in self.rows:
            wanted.setdefault(r.file, set()).add(r.sequence_id)
        out: set[str] = set()
        for f, ids in wanted.items():
            t = open_shard(ds.fs, ds.root, self._files[f]).read(columns=["sequence_id", "texts"])
            for sid, texts in zip(t.column("sequence_id").to_pylist(), t.column("texts").to_pylist()):
                if sid in ids:
                    out.update(texts or [""])
        return sorted(out)

    # ------------------------------------------------------------------ epochs

    def set_epoch(self, epoch: int) -> None:
        """Make the plan of ``epoch`` (deterministic from the seed and the epoch)."""
        if self._plan is not None and self._plan.epoch == epoch:
            return
        cfg = self.config
        rng = np.random.default_rng([cfg.seed, epoch])
        src = [r for r in self.rows if not r.augmented]
        aug = [r for r in self.rows if r.augmented]
        if cfg.augmented_share is not None:
            want = int(round(cfg.augmented_share / (1 - cfg.augmented_share) * len(src)))
            pick = rng.permutation(len(aug))[: min(want, len(aug))]
            aug = [aug[i] for i in sorted(pick)]
        chosen = src + aug
        groups: dict[tuple[int, int], list[RowRef]] = {}
        for r in chosen:
            groups.setdefault((r.file, r.group), []).append(r)
        keys = sorted(groups)
        keys = [keys[i] for i in rng.permutation(len(keys))]
        mine, longest = self._share(keys, groups, epoch)
        order: list[RowRef] = []
        for i in range(0, len(mine), cfg.shuffle_groups):
            rows = [r for k in mine[i:i + cfg.shuffle_groups] for r in groups[k]]
            order.extend(rows[j] for j in rng.permutation(len(rows)))
        # as many windows as the longest rank's: its first ones again (with their own starts), so every
        # rank trains the same number of batches an epoch (DDP's all-reduces paired, epochs in step)
        order += [order[i % len(order)] for i in range(longest - len(order))]
        L = cfg.length
        starts = np.array([rng.integers(0, r.num_frames - L + 1) if r.num_frames > L else 0 for r in order], np.int64)
        if cfg.start == "first":
            starts[:] = 0
        self._plan = _Plan(epoch, order, starts, rng.integers(0, 2**31 - 1, len(order)))

    def _share(self, keys: list[tuple[int, int]], groups: dict[tuple[int, int], list[RowRef]],
               epoch: int) -> tuple[list[tuple[int, int]], int]:
        """This rank's row groups of the epoch (disjoint from every other rank's), in ``keys``'
        order, and the windows of the longest rank's share: each group in turn goes to the rank
        with the fewest windows so far (every rank computes the same split). A world of one: all."""
        cfg = self.config
        if cfg.world_size == 1:
            return keys, sum(len(g) for g in groups.values())
        load, mine = [0] * cfg.world_size, []
        for k in keys:
            owner = load.index(min(load))
            load[owner] += len(groups[k])
            if owner == cfg.rank:
                mine.append(k)
        if min(load) == 0:
            raise ValueError(f"data: epoch {epoch} has {len(keys)} row groups for {cfg.world_size} processes, so "
                             f"rank {load.index(0)} reads none; use fewer processes or build the shards with "
                             f"smaller row groups (shards.row_group_rows)")
        return mine, max(load)

    def __len__(self) -> int:
        if self._plan is None:
            self.set_epoch(0)
        return len(self._plan.rows)

    # ------------------------------------------------------------------ reading

    def _group(self, file: int, group: int) -> dict:
        if os.getpid() != self._pid:  # a DataLoader worker: its own open files and cache
            self._open, self._groups, self._pid = {}, OrderedDict(), os.getpid()
        key = (file, group)
        if key in self._groups:
            self._groups.move_to_end(key)
            return self._groups[key]
        if file not in self._open:
            ds = Dataset.open(self.location)
            if ds.lock_sha256 != self.lock_sha256:
                raise DatasetError("lock.json", "changed since the training data was indexed (a new build committed)")
            self._open[file] = open_shard(ds.fs, ds.root, self._files[file])
        t = self._open[file].read_row_group(group, columns=_WINDOW_COLUMNS)
        c = {n: t.column(n) for n in _WINDOW_COLUMNS}
        frames = [frame_features(j.reshape(-1, 52, 3), h, r, tr) for j, h, r, tr in
                  zip(to_frames(c["joints"], 156), to_frames(c["hand_rot"], 30), to_frames(c["obj_rot6d"], 6),
                      to_frames(c["obj_trans"], 3))]
        data = {"frames": frames, "contacts": to_frames(c["contacts"], 52),
                "foot_contacts": to_frames(c["foot_contacts"], 4),
                "texts": c["texts"].to_pylist(), "betas": to_lists(c["betas"]), "gender": c["gender"].to_pylist(),
                "object_id": c["object_id"].to_pylist()}
        self._groups[key] = data
        while len(self._groups) > self.config.shuffle_groups:
            self._groups.popitem(last=False)
        return data

    def __getitem__(self, index: int | tuple[int, int]) -> dict:
        """The window at ``index``: a position in the current epoch's plan, or ``(epoch,
        position)``, a position in that epoch's plan (what the samplers below give, so that a
        DataLoader worker that outlives an epoch reads the epoch it is asked for)."""
        if isinstance(index, tuple):
            epoch, position = index
            self.set_epoch(int(epoch))
        else:
            position = index
            if self._plan is None:
                self.set_epoch(0)
        if not 0 <= position < len(self._plan.rows):
            raise IndexError(f"position {position} outside epoch {self._plan.epoch}'s {len(self._plan.rows)} windows")
        ref = self._plan.rows[position]
        g = self._group(ref.file, ref.group)
        L, s = self.config.length, int(self._plan.starts[position])
        x = self.normaliser.normalise(self._window(g["frames"][ref.row], s))
        n = len(x)
        out_x = np.zeros((L, FRAME), np.float32)
        out_x[:n] = x
        contacts = np.zeros((L, 52), bool)
        contacts[:n] = g["contacts"][ref.row][s:s + L]
        feet = np.zeros((L, 4), bool)
        feet[:n] = g["foot_contacts"][ref.row][s:s + L]
        mask = np.arange(L) < n
        texts = g["texts"][ref.row] or [""]
        caption = texts[int(self._plan.caption_seeds[position]) % len(texts)]
        return {"x": torch.from_numpy(out_x), "mask": torch.from_numpy(mask), "contacts": torch.from_numpy(contacts),
                "foot_contacts": torch.from_numpy(feet),
                "bps": torch.from_numpy(self.bps[g["object_id"][ref.row]]),
                "object_points": torch.from_numpy(self.points[g["object_id"][ref.row]]),
                "body_shape": torch.from_numpy(body_shape(g["betas"][ref.row], g["gender"][ref.row])),
                "caption": caption, "sequence_id": ref.sequence_id, "start": s, "frames": n}


def body_shape(betas: np.ndarray | None, gender: str | None) -> np.ndarray:
    """(13,) float32: the first 10 betas (zeros where none are given) and the gender one-hot in
    GENDERS order (neutral when unknown)."""
    out = np.zeros(BETAS + len(GENDERS), np.float32)
    if betas is not None:
        b = np.asarray(betas, np.float32)[:BETAS]
        out[: len(b)] = b
    out[BETAS + (GENDERS.index(gender) if gender in GENDERS else 0)] = 1.0
    return out


class ResumableSampler(torch.utils.data.Sampler):
    """``(epoch, position)`` indices of the current epoch's plan from ``position`` on (the epoch
    travels with each index: persistent DataLoader workers keep their copy of the dataset from
    one epoch to the next). ``state_dict`` /
    ``load_state_dict`` hold (epoch, position); the trainer advances ``position`` by the windows
    it consumed, so a resumed run continues with the next unseen window."""

    def __init__(self, dataset: WindowDataset, epoch: int = 0, position: int = 0):
        self.dataset = dataset
        self.epoch, self.position = epoch, position

    def __iter__(self):
        epoch = self.epoch
        self.dataset.set_epoch(epoch)
        return ((epoch, p) for p in range(self.position, len(self.dataset)))

    def __len__(self) -> int:
        self.dataset.set_epoch(self.epoch)
        return max(len(self.dataset) - self.position, 0)

    def advance(self, windows: int) -> None:
        """Count ``windows`` as consumed; at the end of the plan, move to the next epoch."""
        self.position += windows
        if self.position >= len(self.dataset):
            self.epoch, self.position = self.epoch + 1, 0

    def state_dict(self) -> dict:
        return {"epoch": self.epoch, "position": self.position}

    def load_state_dict(self, state: dict) -> None:
        self.epoch, self.position = int(state["epoch"]), int(state["position"])


class ResumableBatchSampler(torch.utils.data.Sampler):
    """Full batches of ``batch_size`` ``(epoch, position)`` indices of the sampler's epoch, from its position on (the
    windows left over at an epoch's end, fewer than a batch, are skipped that epoch; the shuffle
    differs per epoch). ``advance`` counts one batch as consumed and moves to the next epoch when
    no full batch is left, so the state held in a checkpoint is the next batch to train on."""

    def __init__(self, sampler: ResumableSampler, batch_size: int):
        if not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size: must be a positive integer, got {batch_size!r}")
        self.sampler, self.batch_size = sampler, batch_size

    def batches_per_epoch(self) -> int:
        self.sampler.dataset.set_epoch(self.sampler.epoch)
        return len(self.sampler.dataset) // self.batch_size

    def __iter__(self):
        B, s = self.batch_size, self.sampler
        epoch = s.epoch
        s.dataset.set_epoch(epoch)
        for p in range(s.position, len(s.dataset) - B + 1, B):
            yield [(epoch, q) for q in range(p, p + B)]

    def __len__(self) -> int:
        self.sampler.dataset.set_epoch(self.sampler.epoch)
        return max((len(self.sampler.dataset) - self.sampler.position) // self.batch_size, 0)

    def advance(self) -> None:
        s, B = self.sampler, self.batch_size
        s.position += B
        s.dataset.set_epoch(s.epoch)
        if s.position + B > len(s.dataset):
            s.epoch, s.position = s.epoch + 1, 0

    def state_dict(self) -> dict:
        return self.sampler.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.sampler.load_state_dict(state)
