"""Reading object meshes: one file (OBJ, PLY, STL, OFF, GLB) or a categorised folder of them.

Bad meshes are repaired where that is safe and skipped otherwise, each with a reason; reading a
folder never fails because of one file. Scanned meshes that no exact repair closes (hundreds of
overlapping open and closed patches, non-manifold edges) keep their look and get a wrapped
watertight solid for every geometric measure (:func:`wrap_mesh`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from ..objects import PreparedObject

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")
MIN_DIAGONAL = 0.01  # metres; smaller is almost surely a unit mistake
MAX_DIAGONAL = 10.0  # metres
DEBRIS_AREA = 0.01  # components below this fraction of the total area are dropped
MAX_PATCH_AREA = 0.1  # hole patches may add at most this fraction of the surface area
# Wrapping (a mesh the exact repairs cannot close), as fractions of the bounding-box diagonal:
WRAP_ALPHA = 0.02  # cavities and gaps narrower than about this are closed over
WRAP_OFFSET = 0.002  # the wrap lies this far outside the input surface
WRAP_TOLERANCE = 0.03  # the wrap's Hausdorff distance to the input may be at most this
MIN_THICKNESS = 0.005  # a mesh thinner than this (along its thinnest principal axis) is a flat sheet
WRAP_CHECK_SAMPLES = 4000  # surface samples of each side for the Hausdorff distance


class MeshError(ValueError):
    """A mesh that cannot be used, with the reason."""


@dataclass(frozen=True)
class CleanMesh:
    """A usable mesh. ``vertices``/``faces`` keep the input's look; when they are not themselves a
    watertight solid (a scan of overlapping patches), ``solid_vertices``/``solid_faces`` are the
    watertight, manifold wrap of them that signed distances, samples and BPS are computed on."""

    vertices: np.ndarray  # (V, 3) float64, metres
    faces: np.ndarray  # (F, 3) int64
    repairs: tuple[str, ...]  # what was repaired, for the log
    solid_vertices: np.ndarray | None = None  # (V', 3) float64, metres
    solid_faces: np.ndarray | None = None  # (F', 3) int64

    @property
    def solid(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(vertices, faces) of the separate solid, or None when the mesh is its own solid."""
        return None if self.solid_vertices is None else (self.solid_vertices, self.solid_faces)


def _load(path: Path):
    import trimesh

    try:
        # load(force="mesh") is load_scene(...).to_mesh(), which turns a point cloud into an empty
        # mesh (no vertices either): look at the scene's geometry first
        scene = trimesh.load_scene(str(path), process=False)
        geometry = list(scene.geometry.values())
        loaded = scene.to_mesh()
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise MeshError(f"unreadable: {type(exc).__name__}: {exc}") from None
    has_faces = any(isinstance(g, trimesh.Trimesh) and len(g.faces) for g in geometry)
    if not isinstance(loaded, trimesh.Trimesh) or (not has_faces and any(
            isinstance(g, trimesh.PointCloud) for g in geometry)):
        raise MeshError("no triangle mesh in the file (a point cloud has no surface to use)")
    return loaded


def clean_mesh(vertices: np.ndarray, faces: np.ndarray, scale: float = 1.0) -> CleanMesh:
    """Check and repair a mesh; raise :class:`MeshError` when it cannot be made usable.

    vertices (V, 3), faces (F, 3). Exact repairs first, which keep the surface as it is: merging
    duplicate vertices, dropping degenerate and duplicate faces, dropping debris components,
    filling small holes, fixing winding, uniting several watertight components. A mesh they
    cannot make one watertight solid (overlapping open patches, non-manifold edges, flipped
    faces, open shells: scanned objects) is wrapped instead (:func:`wrap_mesh`): the mesh keeps its
    look and the wrap becomes its solid. Refuses: empty, non-finite, implausible size, a flat sheet
    (thinner than ``MIN_THICKNESS`` of its diagonal: no volume), a wrap farther than
    ``WRAP_TOLERANCE`` from the input.
    """
    import trimesh

    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.size == 0 or f.size == 0:
        raise MeshError("empty mesh (no vertices or no faces)")
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise MeshError(f"not a triangle mesh (vertices {v.shape}, faces {f.shape})")
    if not np.isfinite(v).all():
        raise MeshError("non-finite (NaN or inf) vertex coordinates")
    if f.min() < 0 or f.max() >= len(v):
        raise MeshError("face indices out of range")
    repairs = []
    mesh = trimesh.Trimesh(v * scale, f, process=False)
    n_faces = len(mesh.faces)
    mesh.merge_vertices()
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.update_faces(mesh.unique_faces())
    mesh.remove_unreferenced_vertices()
    if len(mesh.faces) < n_faces:
        repairs.append(f"dropped {n_faces - len(mesh.faces)} degenerate or duplicate faces")
    if len(mesh.faces) < 4:
        raise MeshError("fewer than 4 usable faces")
    diag = float(np.linalg.norm(mesh.extents))
    if not MIN_DIAGONAL <= diag <= MAX_DIAGONAL:
        raise MeshError(f"implausible size: bounding-box diagonal {diag:.4g} m "
                        f"(expected {MIN_DIAGONAL}-{MAX_DIAGONAL} m; check the unit option)")
    thin = thinnest_extent(mesh.vertices)
    if thin < MIN_THICKNESS * diag:
        raise MeshError(f"no usable volume: a flat sheet ({1000 * thin:.1f} mm thick over a {diag:.3g} m diagonal)")
    look = mesh.copy()
    try:
        solid, exact = _exact_repair(mesh)
    except _NotExact as why:
        sv, sf, done = wrap_mesh(look.vertices, look.faces, reason=str(why))
        return CleanMesh(np.asarray(look.vertices), np.asarray(look.faces), tuple(repairs + done), sv, sf)
    return CleanMesh(np.asarray(solid.vertices), np.asarray(solid.faces), tuple(repairs + exact))


class _NotExact(Exception):
    """The exact repairs cannot make the mesh one watertight solid (the message says why)."""


def _exact_repair(mesh):
    """The repairs that keep the surface: -> (watertight trimesh, repairs), or raise _NotExact."""
    import trimesh

    repairs = []
    parts = mesh.split(only_watertight=False, repair=False)
    if len(parts) > 1:
        areas = np.array([p.area for p in parts])
        keep = [p for p, a in zip(parts, areas) if a >= DEBRIS_AREA * areas.sum()]
        if not keep:
            raise _NotExact(f"{len(parts)} components, none a solid of its own")
        if len(keep) < len(parts):
            repairs.append(f"dropped {len(parts) - len(keep)} debris components")
        parts = keep
    fixed = []
    for p in parts:
        if not p.is_watertight:
            area = p.area
            trimesh.repair.fill_holes(p)
            if not p.is_watertight:
                p = _meshlab_close_holes(p)
            if not p.is_watertight:
                raise _NotExact("not watertight and its holes could not be closed")
            if p.area - area > MAX_PATCH_AREA * area:
                raise _NotExact(f"closing its holes would add {100 * (p.area - area) / area:.0f}% of its area")
            repairs.append("closed holes")
        if not p.is_winding_consistent or p.volume < 0:
            trimesh.repair.fix_normals(p)
            if not p.is_winding_consistent or p.volume <= 0:
                raise _NotExact("its faces cannot be wound consistently")
            repairs.append("fixed face winding")
        fixed.append(p)
    if len(fixed) == 1:
        return fixed[0], repairs
    try:
        united = trimesh.boolean.union(fixed, engine="manifold")
    except Exception as exc:  # noqa: BLE001 -- manifold3d refuses inputs in many ways
        raise _NotExact(f"{len(fixed)} components could not be united ({exc})") from None
    if not united.is_watertight:
        raise _NotExact(f"{len(fixed)} components do not unite into one watertight solid")
    return united, repairs + [f"united {len(fixed)} components"]


def thinnest_extent(vertices: np.ndarray) -> float:
    """Extent (metres) of the points (V, 3) along their thinnest principal axis."""
    v = np.asarray(vertices, dtype=np.float64)
    c = v - v.mean(0)
    _, _, axes = np.linalg.svd(c, full_matrices=False)
    proj = c @ axes[-1]
    return float(proj.max() - proj.min())


def wrap_mesh(vertices: np.ndarray, faces: np.ndarray, reason: str = "",
              alpha: float = WRAP_ALPHA, offset: float = WRAP_OFFSET,
              tolerance: float = WRAP_TOLERANCE) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """A watertight, 2-manifold, outward-wound surface around any triangle soup (vertices (V, 3),
    faces (F, 3), metres): CGAL's alpha wrapping through pymeshlab, which needs no orientation,
    manifoldness or closed patches of its input and guarantees a closed manifold output. ``alpha``
    (cavities narrower than about it are bridged) and ``offset`` (the wrap's distance outside
    the input) are fractions of the bounding-box diagonal; an open shell comes out as a closed
    wall about two offsets thick.

    Returns (vertices (V', 3), faces (F', 3), repairs). Raises :class:`MeshError` for a flat sheet
    (thinner than ``MIN_THICKNESS`` of the diagonal: no volume to wrap) and when the wrap's
    Hausdorff distance to the input exceeds ``tolerance`` of the diagonal."""
    import pymeshlab
    import trimesh

    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    diag = float(np.linalg.norm(v.max(0) - v.min(0)))
    thin = thinnest_extent(v)
    if thin < MIN_THICKNESS * diag:
        raise MeshError(f"no usable volume: a flat sheet ({1000 * thin:.1f} mm thick over a {diag:.3g} m diagonal)")
    ms = pymeshlab.MeshSet()
    # as a soup of separate triangles: with shared vertices, pymeshlab's wrap can lose the parts
    # of a mesh that meet only along a non-manifold edge
    ms.add_mesh(pymeshlab.Mesh(v[f].reshape(-1, 3), np.arange(3 * len(f), dtype=np.int32).reshape(-1, 3)))
    try:
        ms.generate_alpha_wrap(alpha=pymeshlab.PercentageValue(100 * alpha),
                               offset=pymeshlab.PercentageValue(100 * offset))
    except Exception as exc:  # noqa: BLE001 -- PyMeshLabException
        raise MeshError(f"could not be wrapped into a solid ({exc}); {reason}") from None
    m = ms.current_mesh()
    wrap = trimesh.Trimesh(m.vertex_matrix(), m.face_matrix(), process=True)
    if not wrap.is_winding_consistent or wrap.volume < 0:
        trimesh.repair.fix_normals(wrap)
    if not (wrap.is_watertight and wrap.is_winding_consistent and wrap.volume > 0):
        raise MeshError(f"its wrap is not a closed solid ({reason})")
    h = hausdorff(v, f, np.asarray(wrap.vertices), np.asarray(wrap.faces))
    if h > tolerance * diag:
        raise MeshError(f"its wrap lies {1000 * h:.1f} mm from it (more than {100 * tolerance:.0f}% of its "
                        f"{diag:.3g} m diagonal); {reason}")
    notes = []  # (the distance above is to the whole input, debris included)
    bodies = wrap.split(only_watertight=True)
    if len(bodies) > 1:  # scan debris floating apart from the object: wrapped on its own, dropped
        volumes = np.array([b.volume for b in bodies])
        keep = [b for b, vol in zip(bodies, volumes) if vol >= DEBRIS_AREA * volumes.sum()]
        if len(keep) < len(bodies):
            notes.append(f"dropped {len(bodies) - len(keep)} debris components of the wrap")
            wrap = trimesh.util.concatenate(keep)
    # a wall two offsets thick around an open shell has about the volume of half the wrap's area
    # times two offsets; a solid has far more. (Not the input's area: overlapping scan patches
    # count the same surface many times over.)
    wall = wrap.area * offset * diag
    kind = "an open shell, closed as a wall" if wrap.volume < 3 * wall else "a watertight solid"
    return (np.asarray(wrap.vertices), np.asarray(wrap.faces), [
        f"wrapped into {kind} ({reason}): alpha wrap, alpha {1000 * alpha * diag:.1f} mm, offset "
        f"{1000 * offset * diag:.1f} mm, {len(wrap.faces)} faces, Hausdorff distance to the mesh {1000 * h:.1f} mm"]
        + notes)


def hausdorff(v_a: np.ndarray, f_a: np.ndarray, v_b: np.ndarray, f_b: np.ndarray,
              samples: int = WRAP_CHECK_SAMPLES, seed: int = 0) -> float:
    """Symmetric Hausdorff distance (metres) of two triangle meshes (vertices (V, 3), faces (F, 3)),
    estimated on ``samples`` area-uniform points of each surface plus their vertices."""
    import open3d as o3d
    import trimesh

    def scene(v, f):
        s = o3d.t.geometry.RaycastingScene()
        s.add_triangles(o3d.core.Tensor(np.asarray(v, np.float32)), o3d.core.Tensor(np.asarray(f, np.uint32)))
        return s

    def points(v, f):
        pts, _ = trimesh.sample.sample_surface(trimesh.Trimesh(v, f, process=False), samples, seed=seed)
        return np.concatenate([np.asarray(pts), np.asarray(v)]).astype(np.float32)

    d_ab = scene(v_b, f_b).compute_distance(o3d.core.Tensor(points(v_a, f_a))).numpy().max()
    d_ba = scene(v_a, f_a).compute_distance(o3d.core.Tensor(points(v_b, f_b))).numpy().max()
    return float(max(d_ab, d_ba))


def _meshlab_close_holes(mesh):
    """Second attempt at closing holes, with pymeshlab (handles holes trimesh's filler cannot)."""
    import pymeshlab
    import trimesh

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(mesh.vertices, mesh.faces))
    try:
        ms.meshing_repair_non_manifold_edges()
        ms.meshing_close_holes(maxholesize=10000)
    except Exception:  # pymeshlab raises PyMeshLabException for filters that cannot run
        return mesh
    m = ms.current_mesh()
    return trimesh.Trimesh(m.vertex_matrix(), m.face_matrix(), process=True)


def read_mesh(path: str | Path, scale: float = 1.0, up_axis: str = "y") -> CleanMesh:
    """Read and clean one mesh file; ``scale`` converts its unit to metres, ``up_axis`` (the axis
    its library calls up: "y", "z" or "auto") says how it is turned y-up (:func:`turn_y_up`)."""
    path = Path(path)
    if not path.is_file():
        raise MeshError(f"file not found: {path}")
    m = _load(path)
    return turn_y_up(clean_mesh(m.vertices, m.faces, scale), up_axis)


def turn_y_up(mesh: CleanMesh, up_axis: str) -> CleanMesh:
    """The mesh in a y-up frame. ``up_axis``: "y" (as it is), "z" (turned by the z-up -> y-up
    rotation), or "auto": z when the mesh stands in one of its stable poses (within
    :data:`pipeline.metrics.REST_ANGLE`) with +z up and not with +y up, else y -- a guess at the
    library's convention for the stored frame only; nothing a build decides depends on it."""
    if up_axis not in ("y", "z", "auto"):
        raise ValueError(f"up_axis: must be 'y', 'z' or 'auto', got {up_axis!r}")
    if up_axis == "y":
        return mesh
    note = "turned z-up to y-up"
    if up_axis == "auto":
        from ..metrics import REST_ANGLE, stable_poses

        sv, sf = mesh.solid or (mesh.vertices, mesh.faces)
        _, angle = stable_poses(sv, sf).nearest(np.eye(3)[[1, 2]])
        if not (angle[1] <= REST_ANGLE < angle[0]):
            return mesh
        note = (f"turned z-up to y-up (up_axis auto: stable with +z up, {angle[0]:.0f}° from a stable pose with +y up)")
    from ..rotation import Z_UP_TO_Y_UP

    def turn(v):
        return None if v is None else np.asarray(v) @ Z_UP_TO_Y_UP.T

    return CleanMesh(turn(mesh.vertices), mesh.faces, mesh.repairs + (note,), turn(mesh.solid_vertices),
                     mesh.solid_faces)


@dataclass(frozen=True)
class MeshEntry:
    path: Path | str  # a local file, or a store URI
    name: str
    category: str


def category_mapping(text: str, name: str) -> dict:
    """A category map file's {file stem or relative path: category} (JSON when ``name`` ends in
    .json, else YAML)."""
    if name.endswith(".json"):
        return json.loads(text)
    import yaml

    return yaml.safe_load(text) or {}


def list_mesh_folder(root: str | Path, category_map: str | Path | None = None,
                     mapping: dict | None = None) -> list[MeshEntry]:
    """Meshes under ``root``, sorted by path. A mesh's category is its parent folder's name unless
    ``category_map`` (JSON or YAML: {file stem or relative path: category}; or that ``mapping``
    itself) names it."""
    root = Path(root)
    if mapping is None:
        mapping = category_mapping(Path(category_map).read_text(), str(category_map)) if category_map else {}
    out = []
    for p in sorted(root.rglob("*")):
        if p.suffix.lower() not in MESH_SUFFIXES or not p.is_file():
            continue
        rel = p.relative_to(root).as_posix()
        cat = mapping.get(rel, mapping.get(p.stem, p.parent.name if p.parent != root else None))
        out.append(MeshEntry(p, p.stem, cat or "uncategorised"))
    return out


USER_LICENCE = "user-supplied (see the source's own licence)"  # the licence of a user's own mesh


def read_object(path: str, name: str, category: str, scale: float, up_axis: str = "y"
                ) -> tuple[PreparedObject | None, str | None, list[str]]:
    """A library mesh read and prepared: (the object, None, the repairs made), or (None, the
    reason it was refused, []). ``path``: a local file, or a store URI (fetched into a temporary
    folder of the process that runs this)."""
    from ..objects import prepare_object
    from . import remote

    if remote.is_uri(path):
        import tempfile

        with tempfile.TemporaryDirectory(prefix="light-hoi-mesh-") as tmp:
            try:
                local = str(remote.fetch(path, tmp))
            except OSError as exc:
                return None, f"cannot read it from the store ({str(exc).splitlines()[0]})", []
            obj, reason, fixed = read_object(local, name, category, scale, up_axis)
        name_of = remote.plain(path)
        return obj, None if reason is None else reason.replace(local, name_of), [r.replace(local, name_of) for r in fixed]
    try:
        mesh = read_mesh(path, scale, up_axis)
        obj = prepare_object(mesh.vertices, mesh.faces, name=name, category=category,
                             source="mesh_file", licence=USER_LICENCE, solid=mesh.solid)
    except (MeshError, ValueError, RuntimeError) as exc:  # RuntimeError: a geometry library refusing the mesh
        return None, str(exc) if isinstance(exc, ValueError) else f"{type(exc).__name__}: {exc}", []
    return obj, None, [f"{path}: {r}" for r in mesh.repairs]
