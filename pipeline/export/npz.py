"""Export to the joints-npz interchange format (README, "Bring your own data"), which the
``joints_npz`` source reads: ``sequences/<sequence id>.npz`` per row and each object's mesh once
as ``objects/<object id>/<name>.obj`` (in the object's own frame: world = R p + t), plus
``recipe.yaml``, a recipe that ingests the export again (``light-hoi ingest <out>/recipe.yaml``)."""

from __future__ import annotations

import numpy as np

from .common import npz_bytes, obj_bytes

RECIPE = """# Ingests this export again: light-hoi ingest recipe.yaml --out DATASET
name: {name}
output: dataset
sources:
  - kind: joints_npz
    path: sequences
    name: {name}
"""


class NpzWriter:
    """One interchange file per row: joints (T, 52, 3), obj_rot (T, 3, 3), obj_trans (T, 3),
    hand_rot (T, 30) float32; fps; up_axis "y"; object (the mesh, relative to the file);
    object_category; texts; betas and gender when the row has them; and, for information only,
    sequence_id, source_sequence_id, split and kind (the reader does not read them)."""

    name, version = "npz", 1

    def __init__(self, output, objects: dict, dataset_name: str = "export"):
        self.output, self.objects, self.dataset_name = output, objects, dataset_name
        self.meshes: dict[str, str] = {}

    def _mesh(self, object_id: str) -> str:
        if object_id not in self.meshes:
            o = self.objects[object_id]
            rel = f"objects/{object_id}/{o.name}.obj"
            self.output.write(rel, obj_bytes(o.vertices, o.faces))
            self.meshes[object_id] = rel
        return self.meshes[object_id]

    def add(self, rec, tally) -> None:
        arrays = {
            "joints": rec.joints.astype(np.float32), "obj_rot": rec.obj_R.astype(np.float32),
            "obj_trans": rec.obj_t.astype(np.float32), "hand_rot": np.asarray(rec.hand_rot, np.float32),
            "fps": np.float32(rec.fps), "up_axis": np.array("y"), "object": np.array(f"../{self._mesh(rec.object_id)}"),
            "object_category": np.array(rec.object_category), "texts": np.array(list(rec.texts), dtype=str),
            "sequence_id": np.array(rec.sequence_id), "source_sequence_id": np.array(rec.source_sequence_id),
            "split": np.array(rec.split), "kind": np.array(rec.provenance.kind),
        }
        if rec.betas is not None:
            arrays["betas"] = np.asarray(rec.betas, np.float32)
        if rec.gender is not None:
            arrays["gender"] = np.array(rec.gender)
        self.output.write(f"sequences/{rec.sequence_id}.npz", npz_bytes(arrays))

    def finish(self) -> dict:
        self.output.write("recipe.yaml", RECIPE.format(name=self.dataset_name).encode())
        return {"objects": len(self.meshes)}
