"""Writing a dataset's tables: the shards of sequence rows and objects, and the lock, counts and
statistics :func:`pipeline.shards.dataset.commit` commits them with. Ingest, the augmented build
and generated samples all write through :func:`write_tables`; :class:`RowTally` gives the counts
and feature statistics of rows seen a few at a time (a streaming build)."""

from __future__ import annotations

from collections import Counter

import numpy as np

from schemas.arrow import OBJECT_SCHEMA, SEQUENCE_SCHEMA, schema_hash
from schemas.manifest import FileEntry, InputEntry, ItemEntry, Lock, RejectedInput, Stats
from schemas.recipe import ShardSpec

from ..objects import PreparedObject
from ..records import SequenceRecord, objects_table, sequences_table
from ..rotation import matrix_to_rot6d
from ..version import code_version
from .files import make_dirs, resolve
from .stats import STAT_FEATURES, compute, merge
from .writer import ParquetSettings, write_table_shards


class RowTally:
    """Counts and feature statistics of sequence rows seen a few at a time, equal to those of all
    the rows at once: the statistics are merged row by row in the order given (of every row, or
    with ``accepted_only`` of the accepted ones)."""

    def __init__(self, accepted_only: bool = False):
        self.accepted_only = accepted_only
        self.sequences = self.frames = self.accepted = 0
        self.augmented_accepted = self.augmented_rejected = self.sources_without_contact = 0
        self.by = {k: Counter() for k in ("by_category", "by_kind", "by_source", "by_split")}
        self.features = {name: compute(np.zeros((0, d))) for name, d in STAT_FEATURES.items()}

    def add(self, records: list[SequenceRecord]) -> "RowTally":
        for r in records:
            self.sequences += 1
            self.frames += r.num_frames
            self.accepted += bool(r.quality.accepted)
            for key, value in (("by_category", r.object_category), ("by_kind", r.provenance.kind),
                               ("by_source", r.dataset), ("by_split", r.split)):
                self.by[key][value] += 1
            if r.provenance.kind == "augmented":
                self.augmented_accepted += bool(r.quality.accepted)
                self.augmented_rejected += not r.quality.accepted
            elif r.provenance.kind == "source" and r.quality.accepted and not np.asarray(r.contacts).any():
                self.sources_without_contact += 1
            if r.quality.accepted or not self.accepted_only:
                parts = {"joints": r.joints.reshape(len(r.joints), -1), "hand_rot": r.hand_rot,
                         "obj_rot6d": matrix_to_rot6d(r.obj_R), "obj_trans": r.obj_t}
                for name, v in parts.items():
                    self.features[name] = merge(self.features[name], compute(np.asarray(v, dtype=np.float32)))
        return self

    def counts(self, objects: list[PreparedObject], files: list[FileEntry], rejected: list[RejectedInput]) -> dict:
        """The counts of ``info.json`` (the rows added, these objects, files and rejected inputs)."""
        return {
            "sequences": self.sequences, "objects": len(objects), "frames": self.frames,
            "hours": round(self.frames / 30.0 / 3600.0, 4),
            "by_category": dict(sorted(self.by["by_category"].items())),
            "objects_by_category": dict(sorted(Counter(o.category for o in objects).items())),
            "by_kind": dict(sorted(self.by["by_kind"].items())),
            "by_source": dict(sorted(self.by["by_source"].items())),
            "by_split": dict(sorted(self.by["by_split"].items())),
            "accepted": self.accepted,
            "rejected_inputs": len(rejected),
            "bytes": sum(f.bytes for f in files),
        }


def write_tables(location: str, name: str, recipe_hash: str, shards: ShardSpec, records: list[SequenceRecord],
                 objects: list[PreparedObject], lock_inputs: list[InputEntry], rejected: list[RejectedInput]
                 ) -> tuple[Lock, dict, Stats]:
    """The shards of ``records`` and ``objects`` under ``location`` (nothing committed yet), and the
    lock, counts and stats to commit them with (:func:`pipeline.shards.dataset.commit`); ``name``
    and ``recipe_hash`` say what built them (a recipe, or a sampling run's settings)."""
    fs, root = resolve(location)
    make_dirs(fs, root)
    objects = sorted(objects, key=lambda o: o.object_id)
    records = sorted(records, key=lambda r: r.sequence_id)
    files = write_table_shards(fs, root, [("objects", OBJECT_SCHEMA, objects_table(objects)),
                                          ("sequences", SEQUENCE_SCHEMA, sequences_table(records))],
                               shards.target_bytes, ParquetSettings(row_group_rows=shards.row_group_rows))
    lock = Lock(
        recipe_name=name, recipe_hash=recipe_hash, code_version=code_version(),
        schema_hashes={"sequences": schema_hash(SEQUENCE_SCHEMA), "objects": schema_hash(OBJECT_SCHEMA)},
        files=tuple(files), inputs=tuple(sorted(lock_inputs, key=lambda e: (e.kind, e.id))),
        items=tuple(ItemEntry(r.sequence_id, r.provenance.kind, r.sequence_id, r.object_id, r.quality.accepted,
                              r.quality.reject_reason or "") for r in records),
        rejected_inputs=tuple(sorted(rejected, key=lambda r: (r.origin, r.reason))),
    )
    tally = RowTally().add(records)
    return lock, tally.counts(objects, files, rejected), Stats("", tally.features)
