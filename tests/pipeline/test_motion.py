"""The embedded HOI sequences meet the physical checks of the foundation issue."""

import numpy as np
import pytest

from pipeline.contacts import MeshQuery, joint_object_distances
from pipeline.metrics import lowest_point
from pipeline.skeleton import HAND_JOINTS, bone_lengths
from pipeline.synthetic.motion import ACTIONS, FPS, Infeasible, generate_sequence, keys, plan_feet
from pipeline.synthetic.rig import make_body
from pipeline.synthetic.shapes import generate_instance

COMBOS = [(a, c) for a, cats in ACTIONS.items() for c in cats]


@pytest.fixture(scope="module")
def sequences():
    rng = np.random.default_rng(5)
    out = []
    for action, cat in COMBOS:
        for i in (0, 1):
            inst, _ = generate_instance(cat, i, 0, num_samples=256)
            q = MeshQuery(inst.vertices, inst.faces)
            out.append((action, inst, q, generate_sequence(action, inst, q, rng)))
    return out


def test_every_interaction_type_is_realisable(sequences):
    """Each (action, category) pair makes a motion that does what the action says to the object."""
    assert len(ACTIONS) >= 5 and len(sequences) == 2 * len(COMBOS)
    for action, inst, q, s in sequences:
        low = lowest_point(inst.vertices, s.obj_R, s.obj_t)
        lifted = float(low.max() - low[0])
        travel = float(np.linalg.norm(s.obj_t[:, [0, 2]] - s.obj_t[0, [0, 2]], axis=1).max())
        tilt = float(np.degrees(np.arccos(np.clip(s.obj_R[:, 1, 1], -1, 1))).max())  # object +y from vertical
        pelvis_drop = float(s.joints[0, 0, 1] - s.joints[:, 0, 1].min())
        what = (action, inst.name, round(lifted, 3), round(travel, 3), round(tilt, 1), round(pelvis_drop, 3))
        if action in ("lift_carry", "carry_furniture"):
            assert lifted > 0.05 and travel > 0.3, what
        elif action == "push":
            assert travel > 0.2 and lifted < 0.005, what
        elif action == "sit":
            assert travel < 1e-3 and lifted < 1e-3 and pelvis_drop > 0.05, what
        elif action == "pour":
            assert lifted > 0.05 and tilt > 60, what
        elif action == "drink":
            assert lifted > 0.05 and tilt > 20, what
        else:
            raise AssertionError(f"an action this test does not know: {action}")


def test_duration_body_size_and_bone_lengths(sequences):
    for action, inst, q, s in sequences:
        T = len(s.joints)
        assert 3 * FPS <= T <= 10 * FPS, (action, T)
        assert 1.5 <= s.height <= 1.9
        bl = bone_lengths(s.joints)
        assert np.abs(bl - bl[0]).max() < 1e-3, action
        assert s.hand_rot.shape == (T, 30) and s.contacts.shape == (T, 52) and s.foot_contacts.shape == (T, 4)


def test_no_penetration_and_no_floating(sequences):
    for action, inst, q, s in sequences:
        d = joint_object_distances(q, s.joints, s.obj_R, s.obj_t)
        assert d.min() > -0.01, (action, inst.name, d.min())
        low = lowest_point(inst.vertices, s.obj_R, s.obj_t)
        assert low.min() > -1e-3
        held = (d[:, HAND_JOINTS] < 0.03).any(1)
        assert not ((low > 0.005) & ~held).any(), f"{action}: object floating"
        assert s.joints[..., 1].min() > -1e-3


def test_hands_close_on_the_object(sequences):
    for action, inst, q, s in sequences:
        d = joint_object_distances(q, s.joints, s.obj_R, s.obj_t)
        hand_contact = (d[:, HAND_JOINTS] < 0.03).sum(1)
        assert hand_contact.max() >= 8, f"{action}: fingers never on the object"
        assert s.contacts[:, HAND_JOINTS].any()


def test_planted_feet_do_not_slide(sequences):
    for action, inst, q, s in sequences:
        for ankle in (7, 8):
            a = s.joints[:, ankle]
            floor = a[:, 1].min()
            planted = (a[1:, 1] < floor + 2e-3) & (a[:-1, 1] < floor + 2e-3)
            slide = np.linalg.norm(np.diff(a[:, [0, 2]], axis=0), axis=1)[planted]
            assert slide.max(initial=0) < 1e-3, (action, slide.max())


def test_captions(sequences):
    for action, inst, q, s in sequences:
        assert 1 <= len(s.texts) <= 3 and len(set(s.texts)) == len(s.texts)
        assert all(inst.category in t for t in s.texts)


def test_footsteps_follow_a_walking_root():
    body = make_body(1.7)
    T = 120
    root = np.stack([np.zeros(T), np.linspace(0, 1.5, T)], 1)
    ankles, _ = plan_feet(body, root, np.zeros(T), np.zeros(T, dtype=bool))
    assert np.abs(ankles[-1, :, 2] - 1.5).max() < 0.15  # both feet arrived
    both_moving = (np.linalg.norm(np.diff(ankles, axis=0), axis=-1) > 1e-9).all(1)
    assert not both_moving.any(), "only one foot swings at a time"


def test_keys_interpolates_smoothly():
    k = keys(11, [(0, 0.0), (10, 1.0)])
    assert k[0] == 0 and k[10] == 1 and np.isclose(k[5], 0.5) and (np.diff(k) >= 0).all()


def test_wrong_category_is_refused():
    inst, _ = generate_instance("mug", 0, 0, num_samples=64)
    with pytest.raises(ValueError, match="does not apply") as refused:
        generate_sequence("sit", inst, MeshQuery(inst.vertices, inst.faces), np.random.default_rng(0))
    # a wrong category is a caller's error, not an unlucky draw that the generator would retry
    assert not isinstance(refused.value, Infeasible)
