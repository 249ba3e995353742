import numpy as np
import pytest
import trimesh

from pipeline import objects as ob


@pytest.fixture(scope="module")
def box():
    m = trimesh.creation.box(extents=[0.4, 0.2, 0.3])
    m.apply_translation([1.0, 0.1, -2.0])
    return m


def test_normalisation_centres_and_scales_to_unit_diagonal(box):
    c, s = ob.normalisation(box.vertices)
    n = (box.vertices - c) * s
    lo, hi = n.min(0), n.max(0)
    assert np.allclose((lo + hi) / 2, 0, atol=1e-12)
    assert np.isclose(np.linalg.norm(hi - lo), 1.0)
    with pytest.raises(ValueError, match="degenerate"):
        ob.normalisation(np.zeros((5, 3)))


def test_bps_matches_brute_force():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(300, 3)) * [0.3, 0.1, 0.2]
    v = ob.bps_vector(pts)
    assert v.shape == (6145,)
    basis = ob.bps_basis()
    assert np.linalg.norm(basis, axis=1).max() <= 1.0
    centred = pts - pts.mean(0)
    d = np.linalg.norm(basis[:, None] - centred[None], axis=-1)
    want = centred[d.argmin(1)] - basis
    assert np.allclose(v[:3072].reshape(-1, 3), want, atol=1e-6)
    radius = np.linalg.norm(centred, axis=1).max()
    assert np.isclose(v[-1], radius, rtol=1e-6)
    scaled = centred * (0.95 / radius)
    d2 = np.linalg.norm(basis[:, None] - scaled[None], axis=-1)
    assert np.allclose(v[3072:6144].reshape(-1, 3), scaled[d2.argmin(1)] - basis, atol=1e-6)


def test_signed_distance_of_a_box_known_answers(box):
    centre = np.array([1.0, 0.1, -2.0])
    q = centre + np.array([[0, 0, 0], [0.3, 0, 0], [0, 0.15, 0], [0.19, 0, 0]])
    d = ob.signed_distance(box.vertices, box.faces, q)
    assert np.allclose(d, [-0.1, 0.1, 0.05, -0.01], atol=1e-5)


def test_sdf_grid_lookup_agrees_with_exact(box):
    grid, lo, hi = ob.sdf_grid(box.vertices, box.faces, resolution=24)
    rng = np.random.default_rng(1)
    q = rng.uniform(lo, hi, size=(200, 3))
    exact = ob.signed_distance(box.vertices, box.faces, q)
    approx = ob.sample_sdf_grid(grid, lo, hi, q)
    cell = (hi - lo).max() / 23
    assert np.abs(approx - exact).max() < cell


def test_prepare_object_and_content_ids(box):
    o = ob.prepare_object(box.vertices, box.faces, name="b", category="box", source="t", licence="x",
                          num_samples=512, sdf_resolution=16)
    assert o.surface_points.shape == (512, 3) and o.surface_params is None
    assert np.allclose(np.linalg.norm(o.surface_normals, axis=1), 1, atol=1e-5)
    # samples lie on the surface
    assert np.abs(ob.signed_distance(box.vertices, box.faces, o.surface_points)).max() < 1e-4
    again = ob.prepare_object(box.vertices, box.faces, name="b", category="box", source="t", licence="x",
                              num_samples=512, sdf_resolution=16)
    assert again.object_id == o.object_id and np.array_equal(again.surface_points, o.surface_points)
    moved = box.vertices + [0, 0, 1e-3]
    assert ob.object_id(moved, box.faces, "box") != o.object_id
    assert ob.object_id(box.vertices, box.faces, "crate") != o.object_id
    with pytest.raises(ValueError, match="vertices: contain NaN"):
        ob.prepare_object(np.full((8, 3), np.nan), box.faces, name="b", category="box", source="t", licence="x")
