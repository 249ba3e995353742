import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from pipeline.synthetic.shapes import CATEGORIES, generate_instance

# (min, max) of the largest bounding-box side, metres: real-world scale
SCALE = {"box": (0.25, 0.7), "chair": (0.6, 1.1), "table": (0.6, 1.5), "stool": (0.4, 0.8),
         "bottle": (0.15, 0.4), "mug": (0.07, 0.15)}
PARTS = {"box": 1, "chair": 6, "table": 5, "stool": 5, "bottle": 1, "mug": 2}


@pytest.fixture(scope="module")
def library():
    return {c: [generate_instance(c, i, 0, num_samples=1024) for i in range(10)] for c in CATEGORIES}


@pytest.mark.parametrize("cat", CATEGORIES)
def test_instances_are_distinct_watertight_and_real_scale(library, cat):
    sizes = set()
    for inst, (pts, nrm, par) in library[cat]:
        m = trimesh.Trimesh(inst.vertices, inst.faces)
        assert m.is_watertight and m.body_count == 1 and m.volume > 0
        assert abs(inst.vertices[:, 1].min()) < 1e-9  # resting on the ground
        lo, hi = SCALE[cat]
        assert lo <= m.extents.max() <= hi, (inst.name, m.extents)
        sizes.add(tuple(np.round(m.extents, 3)))
        assert pts.shape == (1024, 3) and par.shape == (1024, 4)
        assert np.allclose(np.linalg.norm(nrm, axis=1), 1, atol=1e-6)
        assert np.abs(par[:, 1:]).max() <= 1.0 + 1e-6
        assert set(np.unique(par[:, 0]).astype(int)) == set(range(PARTS[cat]))
        # samples lie on the united surface
        d = trimesh.proximity.ProximityQuery(m).signed_distance(pts[:200])
        assert np.abs(d).max() < 1e-3
    assert len(sizes) == 10, "instances are not distinct"


def test_generation_is_deterministic():
    a, sa = generate_instance("chair", 3, 7, num_samples=256)
    b, sb = generate_instance("chair", 3, 7, num_samples=256)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(sa[0], sb[0])
    c, _ = generate_instance("chair", 3, 8, num_samples=256)
    assert c.vertices.shape != a.vertices.shape or not np.allclose(c.vertices, a.vertices)


def test_parametric_coordinates_give_the_true_correspondence(library):
    """Boxes: a point's parametric coordinate is its position divided by the half extents, so the
    point of instance B with the nearest coordinate must lie where q * half_B puts it."""
    (a, (pa, _, qa)), (b, (pb, _, qb)) = library["box"][0], library["box"][1]
    half_b = np.array(b.params["half_extents"])
    _, idx = cKDTree(qb[:, 1:]).query(qa[:, 1:])
    expected = qa[:, 1:] * half_b + np.array([0, half_b[1], 0])
    err = np.linalg.norm(pb[idx] - expected, axis=1) / np.linalg.norm(2 * half_b)
    assert np.median(err) < 0.03


def test_unknown_category():
    with pytest.raises(ValueError, match="category: unknown 'sofa'"):
        generate_instance("sofa", 0, 0)


def test_synthetic_objects_and_sequences_are_made_once_and_each_call_gets_a_copy():
    """The per-process caches of the synthetic library: a second call returns what a fresh
    generation gives, and changing what one call returned does not reach the next."""
    from pipeline.synthetic import library as L

    first = L.synthetic_objects(1, 5, ("box", "bottle"))
    L._synthetic_object.cache_clear()
    fresh = L.synthetic_objects(1, 5, ("box", "bottle"))  # generated again
    again = L.synthetic_objects(1, 5, ("box", "bottle"))  # from the cache
    for a, b, c in zip(first, fresh, again, strict=True):
        assert a.prepared.object_id == b.prepared.object_id == c.prepared.object_id
        np.testing.assert_array_equal(b.prepared.sdf_grid, c.prepared.sdf_grid)
    again[0].prepared.sdf_grid[...] = 9.0
    again[0].instance.vertices[...] = 0.0
    later = L.synthetic_objects(1, 5, ("box", "bottle"))
    np.testing.assert_array_equal(later[0].prepared.sdf_grid, fresh[0].prepared.sdf_grid)
    np.testing.assert_array_equal(later[0].instance.vertices, fresh[0].instance.vertices)

    seq = L.synthetic_sequence(0, later, 5)
    L._SEQUENCES.clear()
    made = L.synthetic_sequence(0, later, 5)
    np.testing.assert_array_equal(seq.joints, made.joints)
    made.joints[...] = 0.0
    np.testing.assert_array_equal(L.synthetic_sequence(0, later, 5).joints, seq.joints)
