"""Capture noise of synthetic sources (pipeline/synthetic/noise.py, ``sources[i].capture_noise``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.contacts import CONTACT_THRESHOLD, MeshQuery, foot_contacts, joint_object_distances
from pipeline.metrics import bone_length_error
from pipeline.skeleton import HAND_JOINTS, bone_lengths
from pipeline.sources.record import validate_raw
from pipeline.synthetic.library import synthetic_objects, synthetic_sequence
from pipeline.synthetic.noise import RAMP_FRAMES, add_capture_noise, noise_rng
from schemas.errors import RecipeError
from schemas.recipe import CaptureNoise, Recipe

ROOT = Path(__file__).resolve().parents[2]
CATS = ("box", "chair", "table", "stool", "bottle", "mug")
FULL = CaptureNoise()  # hand depth 0-8 mm, jitter 3 mm, foot slide 5 cm/s
JITTER = CaptureNoise(hand_depth=None, foot_slide=0.0)
FEET = CaptureNoise(hand_depth=None, jitter=0.0)
HANDS = CaptureNoise(jitter=0.0, foot_slide=0.0)


@pytest.fixture(scope="module")
def objects():
    return synthetic_objects(1, 0, ("box", "mug"))  # lift_carry box, push box, drink mug


@pytest.fixture(scope="module")
def clean(objects):
    """Three clean sequences with the exact distance query of their objects."""
    out = []
    for k in range(3):
        seq = synthetic_sequence(k, objects, 0)
        inst = next(o.instance for o in objects if o.prepared.name == seq.object_name)
        out.append((k, seq, MeshQuery(inst.vertices, inst.faces)))
    return out


def _recipe(**source):
    return Recipe.from_dict({"name": "r", "output": "out",
                             "objects": [{"kind": "synthetic", "instances_per_category": 1}],
                             "sources": [{"kind": "synthetic", "num_sequences": 2, **source}]}, ROOT, CATS)


def test_off_by_default_leaves_sequences_identical(objects, clean):
    assert _recipe().sources[0].capture_noise is None
    assert _recipe(capture_noise=False).sources[0].capture_noise is None
    # the option off is left out of the recipe's content: recipes without it keep their hash
    assert "capture_noise" not in _recipe().content()["sources"][0]
    assert _recipe(capture_noise=False).content_hash() == _recipe().content_hash()
    for k, seq, _ in clean:
        again = synthetic_sequence(k, objects, 0, None, None)
        for name in ("joints", "obj_R", "obj_t", "hand_rot"):
            assert np.array_equal(getattr(again, name), getattr(seq, name))


def test_noise_is_reproducible_and_seeded(objects, clean):
    k, seq, q = clean[0]
    a = synthetic_sequence(k, objects, 0, capture_noise=FULL)
    b = synthetic_sequence(k, objects, 0, capture_noise=FULL)
    c = synthetic_sequence(k, objects, 0, capture_noise=CaptureNoise(seed=1))
    assert np.array_equal(a.joints, b.joints)
    assert not np.allclose(a.joints, seq.joints) and not np.allclose(a.joints, c.joints)
    # the object's motion and the rest are unchanged; the hand scalars follow the noisy joints
    assert np.array_equal(a.obj_R, seq.obj_R) and np.array_equal(a.obj_t, seq.obj_t)
    assert a.texts == seq.texts and a.object_name == seq.object_name
    assert a.hand_rot.shape == seq.hand_rot.shape and not np.allclose(a.hand_rot, seq.hand_rot)
    validate_raw(a)


def test_bone_lengths_preserved(clean):
    for k, seq, q in clean:
        out = add_capture_noise(seq, q, FULL, noise_rng(0, k))
        assert np.abs(bone_lengths(out.joints) - bone_lengths(seq.joints)).max() < 1e-9
        assert bone_length_error(out.joints) < 1e-4
        assert bone_length_error(out.joints.astype(np.float32)) < 1e-4  # as stored


def test_contacting_fingers_end_inside_within_the_range(clean):
    depths = []
    for k, seq, q in clean:
        before = joint_object_distances(q, seq.joints, seq.obj_R, seq.obj_t)[:, HAND_JOINTS]
        out = add_capture_noise(seq, q, HANDS, noise_rng(0, k))
        after = joint_object_distances(q, out.joints, seq.obj_R, seq.obj_t)[:, HAND_JOINTS]
        contact = before < CONTACT_THRESHOLD
        assert contact.sum() > 500
        depths.append(-after[contact])
        # frames well away from any contact of the hands are untouched
        near = np.convolve(contact.any(1), np.ones(2 * RAMP_FRAMES + 3), "same") > 0
        assert np.array_equal(out.joints[~near][:, HAND_JOINTS], seq.joints[~near][:, HAND_JOINTS])
    d = np.concatenate(depths)
    inside = (d >= 0) & (d <= 0.008)
    assert inside.mean() > 0.995, f"{inside.mean():.4f} of {d.size} contacting joint-frames in [0, 8 mm]"
    assert np.percentile(d, 0.5) >= 0 and d.max() <= 0.009
    assert 0.0005 < np.median(d) < 0.0075


def test_hand_depth_is_smooth_in_time(clean):
    for k, seq, q in clean:
        out = add_capture_noise(seq, q, HANDS, noise_rng(0, k))
        off = out.joints[:, HAND_JOINTS] - seq.joints[:, HAND_JOINTS]
        step = np.linalg.norm(np.diff(off, axis=0), axis=-1)
        assert np.percentile(step, 99) < 0.012  # metres per frame: eased in and out, no jump into the surface

        def acc(j):
            return np.linalg.norm(np.diff(j[:, HAND_JOINTS], n=2, axis=0), axis=-1).max()

        assert acc(out.joints) <= 1.25 * acc(seq.joints)


def test_jitter_magnitude_and_correlation(clean):
    stds, lag1 = [], []
    for k, seq, q in clean:
        e = add_capture_noise(seq, q, JITTER, noise_rng(0, k)).joints - seq.joints
        stds.append(e.std())
        x = e.reshape(len(e), -1)
        lag1.append(np.sum(x[1:] * x[:-1]) / np.sum(x * x))
    assert abs(np.mean(stds) - 0.003) < 0.0004, stds
    assert min(lag1) > 0.8, lag1  # low-pass filtered, not white per-frame noise
    e = add_capture_noise(clean[0][1], clean[0][2], CaptureNoise(hand_depth=None, foot_slide=0.0, jitter_frames=0.0),
                          noise_rng(0, 0)).joints - clean[0][1].joints
    x = e.reshape(len(e), -1)
    assert abs(np.sum(x[1:] * x[:-1]) / np.sum(x * x)) < 0.3  # jitter_frames 0: white


def test_feet_drift_while_planted(clean):
    speeds, offsets = [], []
    for k, seq, q in clean:
        out = add_capture_noise(seq, q, FEET, noise_rng(0, k))
        fc = foot_contacts(seq.joints, seq.fps)
        for ankle, foot, (a, b) in ((7, 10, (0, 1)), (8, 11, (2, 3))):
            planted = fc[:, a] & fc[:, b]
            off = (out.joints - seq.joints)[:, [ankle, foot]][..., [0, 2]]
            assert np.abs(off[:, 0] - off[:, 1]).max() < 0.01  # the foot slides as a whole
            v = np.linalg.norm(np.diff(off[:, 1], axis=0), axis=-1) * seq.fps
            speeds.append(v[planted[1:] & planted[:-1]])
            offsets.append(np.linalg.norm(off[:, 1], axis=-1))
    s = np.concatenate(speeds)
    assert s.size > 300 and abs(np.median(s) - 0.05) < 0.01, np.median(s)
    assert 0.01 < np.concatenate(offsets).max() < 0.12  # drifts, but wanders within centimetres


@pytest.mark.parametrize("value, field", [
    ({"jitter": -0.001}, "sources[0].capture_noise.jitter"),
    ({"jitter": "lots"}, "sources[0].capture_noise.jitter"),
    ({"foot_slide": 5}, "sources[0].capture_noise.foot_slide"),
    ({"jitter_frames": -1}, "sources[0].capture_noise.jitter_frames"),
    ({"hand_depth": 0.005}, "sources[0].capture_noise.hand_depth"),
    ({"hand_depth": [0.008, 0.002]}, "sources[0].capture_noise.hand_depth"),
    ({"hand_depth": [0.0, 0.5]}, "sources[0].capture_noise.hand_depth[1]"),
    ({"seed": 1.5}, "sources[0].capture_noise.seed"),
    ({"depth": 0.01}, "sources[0].capture_noise.depth"),
    (3, "sources[0].capture_noise"),
    ("yes", "sources[0].capture_noise"),
])
def test_recipe_validation_names_the_field(value, field):
    with pytest.raises(RecipeError) as err:
        _recipe(capture_noise=value)
    assert err.value.field == field, str(err.value)


def test_only_synthetic_sources_take_capture_noise(tmp_path):
    with pytest.raises(RecipeError) as err:
        Recipe.from_dict({"name": "r", "output": "out", "objects": [],
                          "sources": [{"kind": "joints_npz", "path": str(tmp_path), "capture_noise": True}]},
                         tmp_path, CATS)
    assert err.value.field == "sources[0].capture_noise"


def test_recipe_forms_and_build_hash():
    assert _recipe(capture_noise=True).sources[0].capture_noise == CaptureNoise()
    custom = _recipe(capture_noise={"hand_depth": [0.002, 0.006], "jitter": 0.001, "seed": 4}).sources[0]
    assert custom.capture_noise == CaptureNoise((0.002, 0.006), 0.001, 2.0, 0.05, 4)
    assert _recipe(capture_noise={"hand_depth": False}).sources[0].capture_noise.hand_depth is None
    forms = (None, True, {"jitter": 0.001}, {"seed": 1})
    hashes = {(_recipe() if f is None else _recipe(capture_noise=f)).content_hash() for f in forms}
    assert len(hashes) == 4
    assert _recipe(capture_noise=True).content_hash() == _recipe(capture_noise={}).content_hash()
    assert _recipe(capture_noise=True).content()["sources"][0]["capture_noise"]["hand_depth"] == [0.0, 0.008]


def test_ingest_path_applies_the_option(objects):
    """read_sources hands the source's option to the generator (and none when it is off)."""
    from pipeline.ingest import Library, read_sources

    lib = Library()
    lib.synthetic.extend(objects)
    for o in objects:
        lib.add(o.prepared, o.prepared.name)
    plain = [r for part in read_sources(_recipe(), lib, []) for r in part]
    noisy = [r for part in read_sources(_recipe(capture_noise={"hand_depth": False, "foot_slide": 0.0}), lib, [])
             for r in part]
    assert len(plain) == len(noisy) == 2
    assert np.array_equal(plain[0].joints, synthetic_sequence(0, objects, 0).joints)
    k1 = synthetic_sequence(1, objects, 0, capture_noise=CaptureNoise(hand_depth=None, foot_slide=0.0))
    assert np.array_equal(noisy[1].joints, k1.joints)
    assert not np.allclose(noisy[1].joints, plain[1].joints)
