"""Reading object meshes: one file (OBJ, PLY, STL, OFF, GLB) or a categorised folder of them.

Bad meshes are repaired where that is safe and skipped otherwise, each with a reason; reading a
folder never fails because of one file.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")
MIN_DIAGONAL = 0.01  # metres; smaller is almost surely a unit mistake
MAX_DIAGONAL = 10.0  # metres
DEBRIS_AREA = 0.01  # components below this fraction of the total area are dropped
MAX_PATCH_AREA = 0.1  # hole patches may add at most this fraction of the surface area


class MeshError(ValueError):
    """A mesh that cannot be used, with the reason."""


@dataclass(frozen=True)
class CleanMesh:
    vertices: np.ndarray  # (V, 3) float64, metres
    faces: np.ndarray  # (F, 3) int64
    repairs: tuple[str, ...]  # what was repaired, for the log


def _load(path: Path):
    import trimesh

    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise MeshError(f"unreadable: {type(exc).__name__}: {exc}") from None
    if not isinstance(loaded, trimesh.Trimesh):
        raise MeshError("no triangle mesh in the file")
    return loaded


def clean_mesh(vertices: np.ndarray, faces: np.ndarray, scale: float = 1.0) -> CleanMesh:
    """Check and repair a mesh; raise :class:`MeshError` when it cannot be made usable.

    vertices (V, 3), faces (F, 3). Repairs: merging duplicate vertices, dropping degenerate and
    duplicate faces, dropping debris components, filling holes, fixing winding, uniting several
    watertight components. Refuses: empty, non-finite, implausible size, still not watertight.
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
    parts = mesh.split(only_watertight=False, repair=False)
    if len(parts) > 1:
        areas = np.array([p.area for p in parts])
        keep = [p for p, a in zip(parts, areas) if a >= DEBRIS_AREA * areas.sum()]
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
                raise MeshError("not watertight and its holes could not be closed")
            if p.area - area > MAX_PATCH_AREA * area:
                raise MeshError(f"not watertight: closing its holes would add {100 * (p.area - area) / area:.0f}% "
                                f"of its area (more than {100 * MAX_PATCH_AREA:.0f}% is not a safe repair)")
            repairs.append("closed holes")
        if not p.is_winding_consistent or p.volume < 0:
            trimesh.repair.fix_normals(p)
            repairs.append("fixed face winding")
        fixed.append(p)
    if len(fixed) > 1:
        try:
            mesh = trimesh.boolean.union(fixed, engine="manifold")
        except Exception as exc:
            raise MeshError(f"{len(fixed)} components could not be united: {exc}") from None
        if not mesh.is_watertight:
            raise MeshError(f"{len(fixed)} components do not unite into one watertight solid")
        repairs.append(f"united {len(fixed)} components")
    else:
        mesh = fixed[0]
    return CleanMesh(np.asarray(mesh.vertices), np.asarray(mesh.faces), tuple(repairs))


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


def read_mesh(path: str | Path, scale: float = 1.0) -> CleanMesh:
    """Read and clean one mesh file; ``scale`` converts its unit to metres."""
    path = Path(path)
    if not path.is_file():
        raise MeshError(f"file not found: {path}")
    m = _load(path)
    return clean_mesh(m.vertices, m.faces, scale)


@dataclass(frozen=True)
class MeshEntry:
    path: Path
    name: str
    category: str


def list_mesh_folder(root: str | Path, category_map: str | Path | None = None) -> list[MeshEntry]:
    """Meshes under ``root``, sorted by path. A mesh's category is its parent folder's name unless
    ``category_map`` (JSON or YAML: {file stem or relative path: category}) names it."""
    root = Path(root)
    mapping = {}
    if category_map is not None:
        text = Path(category_map).read_text()
        if str(category_map).endswith(".json"):
            mapping = json.loads(text)
        else:
            import yaml

            mapping = yaml.safe_load(text) or {}
    out = []
    for p in sorted(root.rglob("*")):
        if p.suffix.lower() not in MESH_SUFFIXES or not p.is_file():
            continue
        rel = p.relative_to(root).as_posix()
        cat = mapping.get(rel, mapping.get(p.stem, p.parent.name if p.parent != root else None))
        out.append(MeshEntry(p, p.stem, cat or "uncategorised"))
    return out
