"""Retargeting against a built dataset: read its sequences and objects, find a category's
correspondence model, write one result."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..correspondence.clouds import cloud_of
from ..correspondence.train import Checkpoint, TrainConfig, train_canonicaliser
from ..objects import PreparedObject
from ..records import SequenceRecord, objects_from_table, records_from_table, sequences_table
from ..shards.dataset import Dataset


def load_dataset(location: str | Path) -> tuple[list[SequenceRecord], dict[str, PreparedObject]]:
    """All sequence rows and the objects (by id) of a dataset, verified against its lock."""
    ds = Dataset.open(str(location))
    objects = {o.object_id: o for o in objects_from_table(ds.read("objects"))}
    return records_from_table(ds.read("sequences")), objects


def find(records: list[SequenceRecord], objects: dict[str, PreparedObject], sequence_id: str,
         target_id: str) -> tuple[SequenceRecord, PreparedObject, PreparedObject]:
    """The source row, its object and the target object; ValueError naming what is missing."""
    rec = next((r for r in records if r.sequence_id == sequence_id), None)
    if rec is None:
        raise ValueError(f"sequence: no sequence {sequence_id!r} in the dataset ({len(records)} sequences)")
    if target_id not in objects:
        raise ValueError(f"target: no object {target_id!r} in the dataset ({len(objects)} objects)")
    if rec.object_id not in objects:
        raise ValueError(f"sequence {sequence_id}: its object {rec.object_id} is not in the dataset")
    return rec, objects[rec.object_id], objects[target_id]


def category_model(objects: dict[str, PreparedObject], category: str, checkpoint: str | Path | None = None,
                   config: TrainConfig = TrainConfig(steps=150)) -> Checkpoint:
    """The category's canonicaliser: loaded from ``checkpoint``, else trained on the category's
    objects (sorted by id, so the same objects give the same model)."""
    if checkpoint is not None:
        ck = Checkpoint.load(checkpoint)
        if ck.category != category:
            raise ValueError(f"model: checkpoint {checkpoint} is for {ck.category!r}, the pair needs {category!r}")
        return ck
    clouds = [cloud_of(o) for o in sorted(objects.values(), key=lambda o: o.object_id) if o.category == category]
    return train_canonicaliser(clouds, config)


def write_result(record: SequenceRecord, path: str | Path) -> Path:
    """Write one retargeted sequence: ``.parquet`` (one row of the sequence schema) or ``.npz``
    (joints (T, 52, 3), obj_R (T, 3, 3), obj_t (T, 3), hand_rot, contacts, and the quality)."""
    import pyarrow.parquet as pq

    import io

    import pyarrow as pa

    from ..shards.files import write_file

    path = Path(path)
    if path.suffix == ".parquet":
        sink = pa.BufferOutputStream()
        pq.write_table(sequences_table([record]), sink)
        data = sink.getvalue().to_pybytes()
    elif path.suffix == ".npz":
        buf = io.BytesIO()
        np.savez(buf, joints=record.joints, obj_R=record.obj_R, obj_t=record.obj_t, hand_rot=record.hand_rot,
                 contacts=record.contacts, foot_contacts=record.foot_contacts, fps=record.fps,
                 object_id=record.object_id, source_sequence_id=record.source_sequence_id,
                 accepted=record.quality.accepted, reject_reason=record.quality.reject_reason or "",
                 **{f"quality_{k}": np.nan if v is None else v for k, v in record.quality.metrics.items()})
        data = buf.getvalue()
    else:
        raise ValueError(f"out: expected a .parquet or .npz file, got {path.name}")
    write_file(path, data)  # whole or not at all
    return path

