"""Object preparation (FACTS §3): normalisation, surface samples, signed-distance grid, BPS, ids.

Sign convention: signed distances are negative inside the object and positive outside, in metres
of the object's mesh frame.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from schemas.arrow import BPS_POINTS

NUM_SURFACE_SAMPLES = 4096
SDF_RESOLUTION = 32
SDF_PADDING = 0.05  # metres around the AABB covered by the SDF grid
BPS_RADIUS = 1.0
BPS_SEED = 20190920  # fixed: every object in every dataset shares the same basis
BPS_NORMALISED_RADIUS = 0.95


@dataclass(frozen=True)
class PreparedObject:
    """An object ready for the dataset. P surface samples, V vertices, F faces."""

    object_id: str
    name: str
    category: str
    source: str
    licence: str
    vertices: np.ndarray  # (V, 3) float32, mesh frame, metres
    faces: np.ndarray  # (F, 3) int32
    surface_points: np.ndarray  # (P, 3) float32
    surface_normals: np.ndarray  # (P, 3) float32, unit, outward
    surface_params: np.ndarray | None  # (P, 4) float32 or None for read meshes
    norm_center: np.ndarray  # (3,) AABB centre
    norm_scale: float  # 1 / AABB diagonal
    sdf_min: np.ndarray  # (3,)
    sdf_max: np.ndarray  # (3,)
    sdf_grid: np.ndarray  # (G, G, G) float32, C order over (x, y, z)
    bps: np.ndarray  # (6145,) float32
    shape_params: str | None = None
    # The watertight surface the SDF, samples and BPS were computed on when it is not the mesh
    # itself (a repaired scan): (V', 3) float32 and (F', 3) int32, or None.
    solid_vertices: np.ndarray | None = None
    solid_faces: np.ndarray | None = None

    @property
    def solid(self) -> tuple[np.ndarray, np.ndarray]:
        """The watertight surface (vertices (V', 3), faces (F', 3)) of the signed distances and
        everything built on them (contacts, joint penetration, the SDF grid), the surface samples
        (so the BPS and the body collision measure), the normalisation and the stable poses. The
        mesh (``vertices``, ``faces``), within the wrap's tolerance of it, is what pictures show
        and what the vertex-based measures use: the paper's vertex-sum penetration, the lowest
        point (floating, the ground rule)."""
        if self.solid_vertices is None:
            return self.vertices, self.faces
        return self.solid_vertices, self.solid_faces


def object_id(vertices: np.ndarray, faces: np.ndarray, category: str,
              solid: tuple[np.ndarray, np.ndarray] | None = None) -> str:
    """Content hash of a mesh, its category and (when it has one) its separate solid: ``obj-`` +
    16 hex digits.

    vertices: (V, 3); faces: (F, 3); solid: (vertices (V', 3), faces (F', 3)) or None. Hashes
    float32 / int32 little-endian bytes.
    """
    h = hashlib.sha256()
    h.update(category.encode() + b"\0")
    h.update(np.ascontiguousarray(vertices, dtype="<f4").tobytes())
    h.update(np.ascontiguousarray(faces, dtype="<i4").tobytes())
    if solid is not None:
        h.update(b"solid\0")
        h.update(np.ascontiguousarray(solid[0], dtype="<f4").tobytes())
        h.update(np.ascontiguousarray(solid[1], dtype="<i4").tobytes())
    return "obj-" + h.hexdigest()[:16]


def normalisation(vertices: np.ndarray) -> tuple[np.ndarray, float]:
    """AABB normalisation of FACTS §3: returns (centre (3,), scale) with p_norm = (p - centre) * scale
    having an axis-aligned bounding box centred at 0 with diagonal 1."""
    v = np.asarray(vertices, dtype=np.float64)
    lo, hi = v.min(0), v.max(0)
    diag = float(np.linalg.norm(hi - lo))
    if not np.isfinite(diag) or diag <= 0:
        raise ValueError("vertices: degenerate bounding box (zero or non-finite diagonal)")
    return (lo + hi) / 2, 1.0 / diag


def bps_basis() -> np.ndarray:
    """(1024, 3) basis points uniform in the ball of radius 1, from a fixed seed."""
    rng = np.random.default_rng(BPS_SEED)
    d = rng.normal(size=(BPS_POINTS, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = rng.uniform(size=(BPS_POINTS, 1)) ** (1.0 / 3.0)
    return d * r * BPS_RADIUS


def bps_deltas(points: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """For each basis point, the vector to its nearest cloud point. points (P, 3), basis (B, 3) -> (B, 3)."""
    from scipy.spatial import cKDTree

    _, idx = cKDTree(points).query(basis)
    return points[idx] - basis


def bps_vector(points: np.ndarray) -> np.ndarray:
    """LIGHT's geometry vector (FACTS §3), 6145 numbers.

    points: (P, 3) surface samples in metres. Centred at their centroid: raw deltas (1024 x 3); then
    scaled so the largest centroid distance is 0.95: normalised deltas (1024 x 3); then that largest
    distance (the object's scale).
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"points: expected shape (P, 3) with P > 0, got {pts.shape}")
    centred = pts - pts.mean(0)
    radius = float(np.linalg.norm(centred, axis=1).max())
    if radius <= 0:
        raise ValueError("points: all points coincide")
    basis = bps_basis()
    raw = bps_deltas(centred, basis)
    normed = bps_deltas(centred * (BPS_NORMALISED_RADIUS / radius), basis)
    return np.concatenate([raw.ravel(), normed.ravel(), [radius]]).astype(np.float32)


def signed_distance(vertices: np.ndarray, faces: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Signed distance of ``query`` (..., 3) to the watertight mesh; negative inside. Returns (...)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.asarray(faces, dtype=np.uint32)))
    q = np.ascontiguousarray(query, dtype=np.float32)
    # Three rays for the sign: one ray gets signs wrong near edges.
    return scene.compute_signed_distance(o3d.core.Tensor(q), nthreads=1, nsamples=3).numpy()


def sdf_grid(vertices: np.ndarray, faces: np.ndarray, resolution: int = SDF_RESOLUTION,
             padding: float = SDF_PADDING) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Signed distances on a (G, G, G) grid over the padded AABB. Returns (grid, lo (3,), hi (3,))."""
    v = np.asarray(vertices, dtype=np.float64)
    lo, hi = v.min(0) - padding, v.max(0) + padding
    axes = [np.linspace(lo[i], hi[i], resolution) for i in range(3)]
    q = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    return signed_distance(v, faces, q).astype(np.float32), lo, hi


def sample_sdf_grid(grid: np.ndarray, lo: np.ndarray, hi: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Trilinear lookup in an SDF grid. points (..., 3) in the mesh frame -> (...). Points outside
    the grid get the value at the nearest grid cell plus their distance to the grid box."""
    from scipy.ndimage import map_coordinates

    p = np.asarray(points, dtype=np.float64)
    g = grid.shape[0]
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    idx = (p - lo) / (hi - lo) * (g - 1)
    flat = idx.reshape(-1, 3).T
    inside = map_coordinates(grid.astype(np.float64), np.clip(flat, 0, g - 1), order=1, mode="nearest")
    outside = np.linalg.norm(p.reshape(-1, 3) - np.clip(p.reshape(-1, 3), lo, hi), axis=1)
    return (inside + outside).reshape(p.shape[:-1])


def sample_surface(vertices: np.ndarray, faces: np.ndarray, count: int, seed: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Area-uniform samples. Returns points (count, 3), unit normals (count, 3), face index (count,)."""
    import trimesh

    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    pts, fidx = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return np.asarray(pts), np.asarray(mesh.face_normals[fidx]), np.asarray(fidx)


def _checked(name: str, array: np.ndarray, dtype, num_vertices: int | None = None) -> np.ndarray:
    """A (N, 3) vertex (``num_vertices`` None) or face array with N >= 4, finite, indices in range."""
    a = np.asarray(array, dtype=dtype)
    if a.ndim != 2 or a.shape[1] != 3 or len(a) < 4:
        raise ValueError(f"{name}: expected shape (N, 3) with N >= 4, got {a.shape}")
    if num_vertices is None and not np.isfinite(a).all():
        raise ValueError(f"{name}: contain NaN or inf")
    if num_vertices is not None and (a.min() < 0 or a.max() >= num_vertices):
        raise ValueError(f"{name}: indices outside 0..{num_vertices - 1}")
    return a


def prepare_object(vertices: np.ndarray, faces: np.ndarray, *, name: str, category: str, source: str,
                   licence: str, samples: tuple[np.ndarray, np.ndarray, np.ndarray | None] | None = None,
                   num_samples: int = NUM_SURFACE_SAMPLES, sdf_resolution: int = SDF_RESOLUTION,
                   shape_params: str | None = None,
                   solid: tuple[np.ndarray, np.ndarray] | None = None) -> PreparedObject:
    """Build a :class:`PreparedObject` from a mesh (vertices (V, 3) metres, faces (F, 3)), watertight
    itself or with ``solid`` = (vertices (V', 3), faces (F', 3)), the watertight surface wrapped
    around it (:func:`pipeline.sources.meshes.wrap_mesh`): then the mesh is kept for display and
    the samples, signed distances, normalisation and BPS are the solid's.

    ``samples`` = (points (P, 3), normals (P, 3), params (P, 4) or None) when the caller already has
    surface samples (synthetic objects carry parametric coordinates); otherwise they are drawn here,
    seeded by the object's content id.
    """
    v = _checked("vertices", vertices, np.float32)
    f = _checked("faces", faces, np.int32, len(v))
    sv = sf = None
    if solid is not None:
        sv = _checked("solid[0] (vertices)", solid[0], np.float32)
        sf = _checked("solid[1] (faces)", solid[1], np.int32, len(sv))
    oid = object_id(v, f, category, None if sv is None else (sv, sf))
    gv, gf = (v, f) if sv is None else (sv, sf)
    if samples is None:
        seed = int(oid[4:12], 16)
        pts, nrm, _ = sample_surface(gv, gf, num_samples, seed)
        params = None
    else:
        pts, nrm, params = samples
    centre, scale = normalisation(gv)
    grid, lo, hi = sdf_grid(gv, gf, sdf_resolution)
    return PreparedObject(
        object_id=oid, name=name, category=category, source=source, licence=licence,
        vertices=v, faces=f, solid_vertices=sv, solid_faces=sf,
        surface_points=np.asarray(pts, dtype=np.float32),
        surface_normals=np.asarray(nrm, dtype=np.float32),
        surface_params=None if params is None else np.asarray(params, dtype=np.float32),
        norm_center=centre.astype(np.float32), norm_scale=float(scale),
        sdf_min=lo.astype(np.float32), sdf_max=hi.astype(np.float32), sdf_grid=grid,
        bps=bps_vector(pts), shape_params=shape_params,
    )
