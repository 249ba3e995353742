"""Scanned meshes: the exact repairs where they suffice, else a watertight wrap (CGAL alpha wrap
via pymeshlab) that the SDF, samples, normalisation and BPS use while the mesh keeps its look.

The meshes are built here with the defects scans have. What the code before the wrap (the
previous commit's ``clean_mesh``) made of them, and what it makes of them now:

    mesh                                   before                                   now
    box of six separate overlapping faces  rejected: closing holes adds 100% area   wrapped: a watertight solid
    box fused from 24 partial scans        rejected: holes could not be closed      wrapped: a watertight solid
    box fused from 200 small scan patches  crashed: IndexError (not a MeshError)    wrapped: a watertight solid
    closed box, duplicated + flipped faces usable: duplicates dropped, winding fixed same (exact repairs, no wrap)
    two boxes on an edge + a fin triangle  rejected: holes could not be closed      wrapped: a watertight solid
    open hemisphere bowl (thin shell)      rejected: closing holes adds 54% area    wrapped: an open shell, a wall
    flat sheet                             rejected: holes could not be closed      rejected: no usable volume
    point cloud PLY (vertices only)        rejected: "empty mesh"                   rejected: no triangle mesh
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from pipeline.objects import object_id, prepare_object, sample_sdf_grid, signed_distance
from pipeline.sources import meshes
from pipeline.sources.meshes import MeshError, clean_mesh, hausdorff, read_mesh, thinnest_extent, wrap_mesh

import pymeshlab  # noqa: E402,F401  a dependency: a broken install fails here, it does not skip

BOX = (0.4, 0.3, 0.2)  # extents of the box the box-like scans are of, metres
BOX_AREA = 2 * (BOX[0] * BOX[1] + BOX[1] * BOX[2] + BOX[0] * BOX[2])


# --- the defective meshes -------------------------------------------------------------------------


def soup(parts) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate (vertices, faces) parts without sharing any vertex."""
    vs, fs, n = [], [], 0
    for v, f in parts:
        vs.append(np.asarray(v, dtype=np.float64))
        fs.append(np.asarray(f, dtype=np.int64) + n)
        n += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def six_faces(over: float = 0.004):
    """The box as six separate quads, each ``over`` larger than its face on every side: they
    overlap at the edges and share no vertex (a box modelled as six planes)."""
    h = np.asarray(BOX) / 2
    parts = []
    for axis in range(3):
        u, w = [i for i in range(3) if i != axis]
        for sign in (-1.0, 1.0):
            q = np.zeros((4, 3))
            q[:, axis] = sign * h[axis]
            for k, (su, sw) in enumerate([(-1, -1), (1, -1), (1, 1), (-1, 1)]):
                q[k, u], q[k, w] = su * (h[u] + over), sw * (h[w] + over)
            parts.append((q, [[0, 1, 2], [0, 2, 3]]))
    return soup(parts)


def fused_scans(patches: int = 24, cone: float = 0.55, seed: int = 0, noise: float = 0.0005, subdivide: int = 3):
    """The box as ``patches`` overlapping partial scans: the faces of a subdivided box whose
    centre direction lies within a cone around a random view direction, each patch with its own
    vertices and sub-millimetre noise."""
    rng = np.random.default_rng(seed)
    box = trimesh.creation.box(extents=BOX)
    for _ in range(subdivide):
        box = box.subdivide()
    centre_dir = box.triangles_center / np.linalg.norm(box.triangles_center, axis=1, keepdims=True)
    views = rng.normal(size=(patches, 3))
    views /= np.linalg.norm(views, axis=1, keepdims=True)
    parts = []
    for d in views:
        sub = box.submesh([np.flatnonzero(centre_dir @ d > cone)], append=True)
        parts.append((sub.vertices + rng.normal(scale=noise, size=sub.vertices.shape), sub.faces))
    return soup(parts)


def duplicated_flipped(seed: int = 0):
    """A closed cube (0.3 m) with a fifth of its faces flipped and a fifth duplicated (reversed)."""
    rng = np.random.default_rng(seed)
    box = trimesh.creation.box(extents=(0.3, 0.3, 0.3)).subdivide().subdivide()
    f = box.faces.copy()
    flip = rng.random(len(f)) < 0.2
    f[flip] = f[flip][:, ::-1]
    dup = f[rng.random(len(f)) < 0.2][:, ::-1]
    return np.asarray(box.vertices), np.concatenate([f, dup])


def non_manifold():
    """Two 0.2 m cubes meeting along one edge (after merging, four faces on it) plus a fin
    triangle on another edge of the first (three faces on that one)."""
    a = trimesh.creation.box(extents=(0.2, 0.2, 0.2))
    b = trimesh.creation.box(extents=(0.2, 0.2, 0.2)).apply_translation([0.2, 0.2, 0.0])
    fin = np.array([[-0.1, 0.1, -0.1], [-0.1, 0.1, 0.1], [-0.2, 0.2, 0.0]])  # 135 degrees to both faces
    return soup([(a.vertices, a.faces), (b.vertices, b.faces), (fin, [[0, 1, 2]])])


def open_shell():
    """An open hemisphere bowl (radius 0.15 m): a surface without thickness."""
    s = trimesh.creation.icosphere(subdivisions=3, radius=0.15)
    m = trimesh.Trimesh(s.vertices, s.faces[s.triangles_center[:, 1] < 0.0], process=False)
    m.remove_unreferenced_vertices()
    return np.asarray(m.vertices), np.asarray(m.faces)


def flat_sheet():
    """A 0.4 m square grid of 32 triangles in the plane y = 0."""
    g = np.linspace(-0.2, 0.2, 5)
    x, z = np.meshgrid(g, g)
    v = np.stack([x.ravel(), np.zeros(25), z.ravel()], 1)
    f = [[k, k + 1, k + 6] for i in range(4) for k in range(5 * i, 5 * i + 4)]
    f += [[k, k + 6, k + 5] for i in range(4) for k in range(5 * i, 5 * i + 4)]
    return v, np.array(f)


WRAPPED = {"six_faces": six_faces, "fused_scans": fused_scans, "non_manifold": non_manifold, "open_shell": open_shell}
TRUE_VOLUME = {"six_faces": np.prod(BOX), "fused_scans": np.prod(BOX), "non_manifold": 2 * 0.2**3}
TRUE_AREA = {"six_faces": BOX_AREA, "fused_scans": BOX_AREA, "non_manifold": 2 * 6 * 0.2**2}


@pytest.fixture(scope="module")
def cleaned() -> dict[str, tuple[tuple[np.ndarray, np.ndarray], meshes.CleanMesh]]:
    """Each wrapped defect: (input (vertices, faces), its CleanMesh), cleaned once for the module."""
    out = {}
    for name, build in WRAPPED.items():
        v, f = build()
        out[name] = ((v, f), clean_mesh(v, f))
    return out


def triangles(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """The triangles as a sorted (F, 9) array, each with its corners in lexicographic order: equal
    for two meshes with the same triangles whatever their vertex numbering and winding."""
    tri = np.asarray(v, dtype=np.float64)[np.asarray(f)].round(9)
    tri = np.array([sorted(map(tuple, t)) for t in tri]).reshape(len(tri), 9)
    return tri[np.lexsort(tri.T[::-1])]


def assert_closed_solid(v: np.ndarray, f: np.ndarray) -> trimesh.Trimesh:
    m = trimesh.Trimesh(v, f, process=False)
    assert m.is_watertight and m.is_winding_consistent and m.volume > 0
    return m


def diagonal(v: np.ndarray) -> float:
    return float(np.linalg.norm(np.ptp(v, 0)))


def test_the_built_meshes_have_their_defects():
    def merged(build):
        m = trimesh.Trimesh(*build(), process=False)
        m.merge_vertices()
        return m

    def faces_per_edge(m):
        return np.bincount(np.unique(m.edges_sorted, axis=0, return_inverse=True)[1].ravel())

    six, fused = merged(six_faces), merged(fused_scans)
    assert six.body_count == 6 and not six.is_watertight
    assert fused.body_count == 24 and not fused.is_watertight
    nm = merged(non_manifold)
    assert sorted(faces_per_edge(nm))[-2:] == [3, 4]  # the fin's edge, the edge the cubes share
    dup = trimesh.Trimesh(*duplicated_flipped(), process=False)
    assert not dup.is_winding_consistent and len(dup.faces) > len(np.unique(np.sort(dup.faces, 1), axis=0))
    shell = merged(open_shell)
    assert shell.body_count == 1 and not shell.is_watertight and shell.is_winding_consistent


# --- clean_mesh -----------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(WRAPPED))
def test_a_scan_no_exact_repair_closes_is_wrapped_and_keeps_its_look(cleaned, name):
    (v, f), m = cleaned[name]
    assert m.solid is not None and m.solid_vertices is m.solid[0] and m.solid_faces is m.solid[1]
    # the look is the input's, triangle for triangle (these inputs have no duplicate faces)
    assert len(m.faces) == len(f)
    np.testing.assert_array_equal(triangles(m.vertices, m.faces), triangles(v, f))
    # the solid is a closed, consistently wound surface with positive volume near the input
    solid = assert_closed_solid(*m.solid)
    diag = diagonal(v)
    # within the wrap's alpha of the input, well inside the acceptance check's WRAP_TOLERANCE that
    # wrap_mesh already applies (measured: 0.0090, 0.0064, 0.0166, 0.0070 of the diagonal for the
    # four meshes, against an alpha of 0.02 and a tolerance of 0.03)
    assert hausdorff(v, f, *m.solid, seed=1) <= meshes.WRAP_ALPHA * diag
    assert np.all(m.solid_vertices.min(0) < v.min(0)) and np.all(m.solid_vertices.max(0) > v.max(0))  # outside
    wrapped = [r for r in m.repairs if r.startswith("wrapped into")]
    assert len(wrapped) == 1 and "Hausdorff distance" in wrapped[0]
    if name in TRUE_VOLUME:
        # a solid, its wrap an offset outside it: between the true volume and that plus an offset
        # layer (and a little for the overhanging edges and the bridged notches)
        assert "a watertight solid" in wrapped[0]
        offset = meshes.WRAP_OFFSET * diag
        assert TRUE_VOLUME[name] < solid.volume < TRUE_VOLUME[name] + TRUE_AREA[name] * 2 * offset
        assert solid.volume == pytest.approx(TRUE_VOLUME[name], rel=0.06)


def test_the_open_shell_becomes_a_closed_wall(cleaned):
    (v, f), m = cleaned["open_shell"]
    assert any("open shell" in r for r in m.repairs)
    wall = assert_closed_solid(*m.solid)
    # a wall about two offsets thick over the bowl's area, not the filled half ball
    area = trimesh.Trimesh(v, f).area
    thickness = wall.volume / area
    assert 0.5 * meshes.WRAP_OFFSET * diagonal(v) < thickness < 4 * meshes.WRAP_OFFSET * diagonal(v)
    assert wall.volume < 0.1 * (2 / 3) * np.pi * 0.15**3


def test_duplicated_and_flipped_faces_are_repaired_exactly():
    v, f = duplicated_flipped()
    m = clean_mesh(v, f)
    assert m.solid is None  # the mesh is its own solid: no wrap
    assert not any(r.startswith("wrapped") for r in m.repairs)
    n_dup = len(f) - len(np.unique(np.sort(f, axis=1), axis=0))
    assert n_dup > 0 and f"dropped {n_dup} degenerate or duplicate faces" in m.repairs
    assert "fixed face winding" in m.repairs
    solid = assert_closed_solid(m.vertices, m.faces)
    assert len(m.faces) == len(f) - n_dup
    assert solid.volume == pytest.approx(0.3**3, rel=1e-9)


def test_flat_sheets_and_point_clouds_are_refused_with_a_reason(tmp_path):
    v, f = flat_sheet()
    with pytest.raises(MeshError, match="no usable volume: a flat sheet"):
        clean_mesh(v, f)
    with pytest.raises(MeshError, match="no usable volume: a flat sheet"):
        wrap_mesh(v, f)
    # a folded sheet is not flat: it has a volume to wrap
    folded = v.copy()
    folded[:, 1] = 0.1 * np.abs(folded[:, 0])
    assert clean_mesh(folded, f).solid is not None
    path = tmp_path / "scan_points.ply"
    trimesh.PointCloud(np.random.default_rng(0).normal(scale=0.1, size=(200, 3))).export(path)
    with pytest.raises(MeshError, match="no triangle mesh"):
        read_mesh(path)


# --- wrap_mesh, hausdorff, thinnest_extent --------------------------------------------------------


def test_a_wrap_too_far_from_its_input_is_refused(cleaned):
    (v, f), _ = cleaned["six_faces"]
    with pytest.raises(MeshError, match=r"its wrap lies [\d.]+ mm from it \(more than 0% .*; six quads"):
        wrap_mesh(v, f, reason="six quads", tolerance=1e-4)
    # clean_mesh passes on why the exact repairs failed
    (wrapped,) = [r for r in cleaned["six_faces"][1].repairs if r.startswith("wrapped")]
    assert wrapped.startswith("wrapped into a watertight solid (closing its holes would add ")


def test_hausdorff_and_thinnest_extent_known_answers():
    box = trimesh.creation.box(extents=BOX)
    moved = box.copy().apply_translation([0.01, 0.0, 0.0])
    assert hausdorff(box.vertices, box.faces, moved.vertices, moved.faces) == pytest.approx(0.01, abs=1e-6)
    assert hausdorff(box.vertices, box.faces, box.vertices, box.faces) == pytest.approx(0.0, abs=1e-6)
    # an inner cube: the outer cube's corners are the farthest points (one-sided distances differ)
    outer, inner = trimesh.creation.box(extents=(0.4,) * 3), trimesh.creation.box(extents=(0.2,) * 3)
    assert hausdorff(outer.vertices, outer.faces, inner.vertices, inner.faces) == pytest.approx(
        0.1 * np.sqrt(3), rel=1e-5)
    R = trimesh.transformations.random_rotation_matrix(np.random.default_rng(2).random(3))[:3, :3]
    assert thinnest_extent(box.vertices @ R.T + 5.0) == pytest.approx(0.2, rel=1e-9)
    v, _ = flat_sheet()
    assert thinnest_extent(v) == pytest.approx(0.0, abs=1e-12)


def test_a_scan_of_two_hundred_overlapping_patches():
    v, f = fused_scans(patches=200, cone=0.9, seed=3)
    assert trimesh.Trimesh(v, f, process=False).body_count >= 200  # separate vertices: 200 components
    m = clean_mesh(v, f)
    assert m.solid is not None and len(m.faces) == len(f)
    solid = assert_closed_solid(*m.solid)
    assert solid.volume == pytest.approx(np.prod(BOX), rel=0.06)
    assert any(r.startswith("wrapped into a watertight solid") for r in m.repairs)


# --- prepare_object with a solid ------------------------------------------------------------------


def test_prepare_object_measures_the_solid_and_keeps_the_look(cleaned):
    (v, f), m = cleaned["fused_scans"]
    obj = prepare_object(m.vertices, m.faces, name="scan", category="box", source="mesh_file",
                         licence="test", num_samples=512, sdf_resolution=12, solid=m.solid)
    np.testing.assert_array_equal(obj.vertices, m.vertices.astype(np.float32))
    np.testing.assert_array_equal(obj.faces, m.faces.astype(np.int32))
    sv, sf = obj.solid
    assert sv is obj.solid_vertices and sf is obj.solid_faces
    np.testing.assert_array_equal(sv, m.solid_vertices.astype(np.float32))
    assert sv.dtype == np.float32 and sf.dtype == np.int32
    # the signed distance grid is the solid's: negative at the box's centre, positive outside
    centre = sample_sdf_grid(obj.sdf_grid, obj.sdf_min, obj.sdf_max, np.zeros((1, 3)))[0]
    assert centre == pytest.approx(-BOX[2] / 2, abs=0.02)
    assert sample_sdf_grid(obj.sdf_grid, obj.sdf_min, obj.sdf_max, np.array([[0.3, 0.0, 0.0]]))[0] > 0.05
    assert obj.sdf_grid.min() < 0 < obj.sdf_grid.max()
    np.testing.assert_allclose(obj.sdf_min, sv.min(0) - 0.05, atol=1e-6)
    # the surface samples lie on the solid (an offset outside the look)
    on_solid = signed_distance(sv, sf, obj.surface_points)
    assert np.abs(on_solid).max() < 1e-4
    off_look = meshes.hausdorff(v, f, sv, sf)
    assert off_look > 0.5 * meshes.WRAP_OFFSET * diagonal(v)
    # normalisation and BPS from the solid's samples
    lo, hi = sv.min(0).astype(np.float64), sv.max(0).astype(np.float64)
    np.testing.assert_allclose(obj.norm_center, (lo + hi) / 2, atol=1e-6)
    assert obj.norm_scale == pytest.approx(1 / np.linalg.norm(hi - lo), rel=1e-6)
    assert obj.bps[-1] == pytest.approx(np.linalg.norm(obj.surface_points - obj.surface_points.mean(0), axis=1).max(),
                                        rel=1e-5)
    # the id includes the solid
    assert obj.object_id == object_id(m.vertices, m.faces, "box", m.solid)
    assert obj.object_id != object_id(m.vertices, m.faces, "box")


def test_prepare_object_without_a_solid_and_with_another_one(cleaned):
    (v, f), m = cleaned["six_faces"]
    kwargs = dict(name="quads", category="box", source="mesh_file", licence="test", num_samples=256, sdf_resolution=8)
    with_solid = prepare_object(m.vertices, m.faces, solid=m.solid, **kwargs)
    bare = prepare_object(m.vertices, m.faces, **kwargs)
    assert bare.solid_vertices is None and bare.solid[0] is bare.vertices
    assert with_solid.object_id != bare.object_id
    other = (m.solid_vertices * 1.01, m.solid_faces)
    assert prepare_object(m.vertices, m.faces, solid=other, **kwargs).object_id != with_solid.object_id
    with pytest.raises(ValueError, match="solid\\[1\\]"):
        prepare_object(m.vertices, m.faces, solid=(m.solid_vertices, m.solid_faces + 10**6), **kwargs)


# --- end to end through ingest --------------------------------------------------------------------


def test_ingest_a_fused_scan_library(tmp_path):
    from conftest import write_recipe, write_still_npz

    from pipeline.ingest import ingest
    from pipeline.records import objects_from_table
    from pipeline.shards.dataset import Dataset
    from pipeline.synthetic.shapes import CATEGORIES
    from schemas.recipe import Recipe

    lib = tmp_path / "meshes" / "box"
    lib.mkdir(parents=True)
    v, f = fused_scans()
    trimesh.Trimesh(v, f, process=False).export(lib / "scan.obj")
    seqs = tmp_path / "seqs"
    seqs.mkdir()
    write_still_npz(seqs / "s.npz", "../meshes/box/scan.obj", 12)
    path = write_recipe(tmp_path, objects=[{"kind": "mesh_folder", "path": "meshes"}],
                        sources=[{"kind": "joints_npz", "path": "seqs"}],
                        split={"by": "sequence", "test_fraction": 0.0})
    report = ingest(Recipe.load(path, CATEGORIES))
    assert report.rejected == [] and list(report.lock.rejected_inputs) == []
    assert any(r.startswith(f"{lib / 'scan.obj'}: wrapped into a watertight solid") for r in report.repairs)
    ds = Dataset.open(report.location)
    assert ds.info.counts["sequences"] == 1
    (obj,) = objects_from_table(ds.read("objects"))
    assert obj.name == "scan" and obj.category == "box"
    assert obj.solid_vertices is not None and obj.solid_faces is not None
    assert len(obj.faces) == len(f)  # the look, as scanned
    solid = assert_closed_solid(obj.solid_vertices, obj.solid_faces)
    assert solid.volume == pytest.approx(np.prod(BOX), rel=0.06)
    assert obj.object_id == object_id(obj.vertices, obj.faces, "box", obj.solid)
    assert np.abs(signed_distance(*obj.solid, obj.surface_points)).max() < 1e-4


def test_scan_debris_floating_apart_is_dropped_from_the_solid():
    v, f = fused_scans()
    blob = trimesh.creation.icosphere(subdivisions=2, radius=0.01).apply_translation([0.6, 0.0, 0.0])
    m = meshes.clean_mesh(*soup([(v, f), (blob.vertices, blob.faces)]))
    assert any("dropped 1 debris components of the wrap" in r for r in m.repairs)
    solid = assert_closed_solid(*m.solid)
    assert solid.body_count == 1 and solid.bounds[1, 0] < 0.21  # the blob at x = 0.6 is gone
    assert len(m.faces) == len(f) + len(blob.faces)  # the look keeps every face
