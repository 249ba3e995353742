"""Objects as normalised point clouds (FACTS §3: AABB centred, diagonal 1), the input of the
correspondence network."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..objects import PreparedObject


@dataclass(frozen=True)
class ObjectCloud:
    """P surface samples of one object in its normalised frame."""

    object_id: str
    name: str
    category: str
    points: np.ndarray  # (P, 3), AABB centred, diagonal 1
    normals: np.ndarray  # (P, 3) unit
    params: np.ndarray | None  # (P, 4) parametric coordinates (synthetic objects), else None
    shape_params: str | None = None

    def rotated(self, R: np.ndarray) -> "ObjectCloud":
        """The same object turned by R (3, 3) about its centre."""
        return ObjectCloud(self.object_id, self.name, self.category, self.points @ R.T, self.normals @ R.T,
                           self.params, self.shape_params)


def cloud_of(obj: PreparedObject) -> ObjectCloud:
    pts = (obj.surface_points.astype(np.float64) - obj.norm_center) * obj.norm_scale
    return ObjectCloud(obj.object_id, obj.name, obj.category, pts, obj.surface_normals.astype(np.float64),
                       obj.surface_params, obj.shape_params)


def random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    """n rotations uniform on SO(3) (from normalised Gaussian quaternions): (n, 3, 3)."""
    from ..rotation import quat_to_matrix

    return quat_to_matrix(rng.normal(size=(n, 4)))


def clouds_from_dataset(location: str, category: str) -> list[ObjectCloud]:
    """The objects of ``category`` in a dataset, as normalised clouds, sorted by name then id."""
    from ..records import objects_from_table
    from ..shards.dataset import Dataset

    ds = Dataset.open(location)
    every = objects_from_table(ds.read("objects"))
    objs = [o for o in every if o.category == category]
    if not objs:
        have = sorted({o.category for o in every})
        raise ValueError(f"category: no {category!r} objects in {location} "
                         f"(its categories: {', '.join(have) if have else 'none, it has no objects'})")
    return [cloud_of(o) for o in sorted(objs, key=lambda o: (o.name, o.object_id))]
