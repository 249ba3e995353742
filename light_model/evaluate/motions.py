"""Reading a dataset's motions for evaluation: per sequence the evaluator features, the captions,
what it was generated for (``provenance.generation``'s reference), and on request its physical
metrics and joint–object distances. Streams the sequences table batch by batch (a dataset is never
loaded whole); the objects are prepared once each.

Shapes: T frames (the real frames, cut at ``max_frames``), 549 feature width, 52 joints.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import pyarrow as pa

from light_model.evaluate.features import motion_features
from light_model.evaluate.physical import PhysicalConfig, sequence_physical
from pipeline.contacts import MeshQuery
from pipeline.records import objects_from_table, records_from_table
from pipeline.shards.dataset import Dataset
from schemas.errors import DatasetError

KINDS = ("source", "augmented", "generated")


@dataclass
class EvalMotion:
    sequence_id: str
    texts: list[str]
    features: np.ndarray  # (T, 549) float32
    kind: str
    split: str
    object_id: str
    category: str
    reference: str | None = None  # generated rows: the ground truth it was made for; augmented: its source
    repeat: int = 0  # generated rows: which of that reference's samples (0, 1, ...)
    physical: dict[str, float] = field(default_factory=dict)
    distances: np.ndarray | None = None  # (T, 52) signed joint–object distances


def open_dataset(location: str | os.PathLike, what: str) -> Dataset:
    """The committed dataset at ``location``; ValueError naming ``what`` (the option) when it is not one."""
    try:
        return Dataset.open(location)
    except DatasetError as exc:
        raise ValueError(f"{what} {location}: {exc}") from None
    except OSError as exc:
        raise ValueError(f"{what} {location}: not a dataset ({exc})") from None


def read_motions(location: str | os.PathLike, *, what: str = "--dataset", splits: tuple[str, ...] | None = None,
                 kinds: tuple[str, ...] = KINDS, max_frames: int | None = None,
                 physical: PhysicalConfig | None = None, accepted_only: bool = True,
                 progress: Callable[[int], None] | None = None) -> list[EvalMotion]:
    """The motions of a dataset's rows of ``splits`` (None: all) and ``kinds``, in the dataset's
    order, each cut to its first ``max_frames`` frames. With ``physical`` their physical metrics
    and distances are measured too. Rejected augmented rows are left out unless
    ``accepted_only`` is False. ValueError (naming ``what``) for a folder that is not a dataset
    or rows of another skeleton."""
    ds = open_dataset(location, what)
    objects = {o.object_id: o for o in objects_from_table(ds.read("objects"))}
    queries: dict[str, MeshQuery] = {}
    out: list[EvalMotion] = []
    for batch in ds.iter_batches("sequences", batch_size=64):
        table = pa.Table.from_batches([batch])
        width = getattr(table.schema.field("joints").type.value_type, "list_size", None)
        if width != 156:
            raise ValueError(f"{what} {location}: joints of width {width} per frame, expected 156 (52 joints x 3)")
        for r in records_from_table(table):
            kind = r.provenance.kind
            if kind not in kinds or (splits is not None and r.split not in splits):
                continue
            if accepted_only and not r.quality.accepted:
                continue
            if r.object_id not in objects:
                raise ValueError(f"{what} {location}: sequence {r.sequence_id} names object {r.object_id}, which it lacks")
            obj = objects[r.object_id]
            n = r.num_frames if max_frames is None else min(r.num_frames, max_frames)
            if n < 1:
                continue
            J, R, t = r.joints[:n], r.obj_R[:n], r.obj_t[:n]
            ref, rep = (r.source_sequence_id, 0) if kind == "augmented" else (None, 0)
            if kind == "generated" and r.provenance.generation:
                g = json.loads(r.provenance.generation)
                ref, rep = g.get("reference"), int(g.get("repeat", 0))
            m = EvalMotion(r.sequence_id, list(r.texts), motion_features(J, R, t, obj.surface_points), kind, r.split,
                           r.object_id, r.object_category, ref, rep)
            if physical is not None:
                if r.object_id not in queries:
                    queries[r.object_id] = MeshQuery(*obj.solid)
                m.physical, m.distances = sequence_physical(J, R, t, queries[r.object_id], obj.vertices, r.fps, physical)
            out.append(m)
            if progress is not None:
                progress(len(out))
    return out
