"""Contact labels (FACTS §2): which joints touch the object, and which feet touch the ground."""

from __future__ import annotations

import numpy as np

from .skeleton import FOOT_JOINTS

CONTACT_THRESHOLD = 0.03  # metres, joint to object surface, for training/augmentation labels
FOOT_HEIGHT_THRESHOLD = 0.10  # metres above the ground (ankles sit ~0.07 m high when standing)
FOOT_SPEED_THRESHOLD = 0.20  # metres per second, planar


class MeshQuery:
    """Exact distance queries against one watertight mesh (open3d ``RaycastingScene``).

    vertices (V, 3), faces (F, 3) in the object's mesh frame. Signed distance is negative inside.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        import open3d as o3d

        self._o3d = o3d
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, dtype=np.float32)),
                                 o3d.core.Tensor(np.asarray(faces, dtype=np.uint32)))

    def signed_distance(self, points: np.ndarray, robust_sign: bool = True) -> np.ndarray:
        """points (..., 3) -> (...). Three rays decide the sign (one gets it wrong near edges);
        ``robust_sign=False`` casts one, about three times faster, for points known to be far
        from edges or where a rare sign error is tolerable."""
        q = self._o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32))
        return self.scene.compute_signed_distance(q, nthreads=1, nsamples=3 if robust_sign else 1).numpy()

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance, points (..., 3) -> (...)."""
        q = self._o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32))
        return self.scene.compute_distance(q, nthreads=1).numpy()

    def closest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest surface points (..., 3) and the unit normals of their triangles (..., 3)."""
        q = self._o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32))
        ans = self.scene.compute_closest_points(q, nthreads=1)
        return ans["points"].numpy(), ans["primitive_normals"].numpy()

    def ray_distance(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Distance along each ray to its first surface hit (inf where it hits none).
        origins, directions (..., 3), directions unit -> (...)."""
        rays = np.concatenate([np.asarray(origins, dtype=np.float32), np.asarray(directions, dtype=np.float32)], -1)
        ans = self.scene.cast_rays(self._o3d.core.Tensor(np.ascontiguousarray(rays)), nthreads=1)
        return ans["t_hit"].numpy()


def to_object_frame(points: np.ndarray, obj_R: np.ndarray, obj_t: np.ndarray) -> np.ndarray:
    """World points (T, N, 3) into the object's mesh frame, given its pose R (T, 3, 3), t (T, 3)."""
    return np.einsum("tji,tnj->tni", obj_R, points - obj_t[:, None, :])


def joint_object_distances(query: MeshQuery, joints: np.ndarray, obj_R: np.ndarray, obj_t: np.ndarray,
                           robust_sign: bool = True) -> np.ndarray:
    """Signed distance of every joint to the object surface. joints (T, J, 3) -> (T, J)."""
    return query.signed_distance(to_object_frame(joints, obj_R, obj_t), robust_sign)


def contact_labels(distances: np.ndarray, threshold: float = CONTACT_THRESHOLD) -> np.ndarray:
    """(T, J) signed distances -> (T, J) bool: within ``threshold`` of the surface (or inside)."""
    return distances < threshold


def foot_contacts(joints: np.ndarray, fps: float, height: float = FOOT_HEIGHT_THRESHOLD,
                  speed: float = FOOT_SPEED_THRESHOLD) -> np.ndarray:
    """Ground contact of left ankle, left foot, right ankle, right foot. joints (T, 52, 3) -> (T, 4).

    A joint is in contact when it is below ``height`` and its planar speed (central differences)
    is below ``speed``.
    """
    feet = joints[:, FOOT_JOINTS]
    v = np.gradient(feet[..., [0, 2]], axis=0) * fps if len(joints) > 1 else np.zeros_like(feet[..., :2])
    return (feet[..., 1] < height) & (np.linalg.norm(v, axis=-1) < speed)
