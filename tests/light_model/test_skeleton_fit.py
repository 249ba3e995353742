"""The skeleton fit after sampling: exact bone lengths, the least-squares closest joints (a known
answer for one bone, a constrained solver on a small tree), a consistent motion left where it is,
many motions fitted as one problem the same as each alone (each frame its own stop), and bad
input named."""

import numpy as np
import pytest
from scipy.optimize import minimize

from light_model.skeleton_fit import fit_skeleton
from pipeline.skeleton import PARENTS, bone_lengths

TREE = np.array([-1, 0, 1, 1, 0])  # a root with a chain that forks, and a second child


def _lengths(joints, parents):
    return np.linalg.norm(joints[:, 1:] - joints[:, parents[1:]], axis=-1)


def _skeleton_motion(T, seed):
    """(T, 52, 3) a motion of one skeleton: a rest pose's bones turned by a random rotation per
    frame and bone, each bone keeping its length."""
    rng = np.random.default_rng(seed)
    rest = rng.normal(size=(51, 3))
    rest *= (rng.uniform(0.02, 0.4, size=51) / np.linalg.norm(rest, axis=-1))[:, None]
    out = np.zeros((T, 52, 3))
    out[:, 0] = rng.normal(size=(T, 3))
    for t in range(T):
        for j in range(1, 52):
            q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
            out[t, j] = out[t, PARENTS[j]] + q @ rest[j - 1]
    return out, np.linalg.norm(rest, axis=-1)


def test_one_bone_is_stretched_symmetrically_about_its_midpoint():
    """Two joints a distance d apart held to length L: each moves (d - L) / 2 along the bone."""
    p = np.array([[[0.0, 0.0, 0.0], [0.3, 0.4, 0.0]]])  # d = 0.5
    fit = fit_skeleton(p, np.array([0.2]), parents=np.array([-1, 0]))
    u = np.array([0.6, 0.8, 0.0])
    np.testing.assert_allclose(fit.joints[0, 0], 0.15 * u, atol=1e-6)
    np.testing.assert_allclose(fit.joints[0, 1], 0.35 * u, atol=1e-6)
    assert fit.moved_max == pytest.approx(0.15, abs=1e-6) and fit.moved_mean == pytest.approx(0.15, abs=1e-6)


def test_the_fit_is_what_a_constrained_solver_finds():
    """A small tree, three frames: the fit's joints against SLSQP on the joints themselves with the
    bone lengths as equality constraints (slow, obviously right)."""
    rng = np.random.default_rng(3)
    lengths = np.array([0.3, 0.2, 0.25, 0.15])
    base = np.array([[0, 0, 0], [0, 0, 0.3], [0, 0.2, 0.3], [0.25, 0, 0.3], [0, -0.15, 0]], float)
    raw = base[None] + rng.normal(scale=0.04, size=(3, 5, 3))
    fit = fit_skeleton(raw, lengths, parents=TREE)
    for t in range(3):
        cons = [{"type": "eq", "fun": lambda x, j=j: np.linalg.norm(x.reshape(5, 3)[j] - x.reshape(5, 3)[TREE[j]])
                 - lengths[j - 1]} for j in range(1, 5)]
        ref = minimize(lambda x: ((x - raw[t].ravel()) ** 2).sum(), base.ravel(), constraints=cons, method="SLSQP",
                       options={"ftol": 1e-14, "maxiter": 500})
        assert ref.success
        np.testing.assert_allclose(fit.joints[t], ref.x.reshape(5, 3), atol=2e-5)
    np.testing.assert_allclose(_lengths(fit.joints.astype(float), TREE), np.broadcast_to(lengths, (3, 4)), atol=1e-6)


def test_a_consistent_motion_stays_and_a_noisy_one_gets_its_bones_back():
    clean, lengths = _skeleton_motion(6, seed=0)
    same = fit_skeleton(clean, lengths)
    assert same.moved_max < 1e-5
    noisy = clean + np.random.default_rng(1).normal(scale=0.01, size=clean.shape)
    assert bone_lengths(noisy).std(0).mean() > 1e-3
    fit = fit_skeleton(noisy, lengths)
    np.testing.assert_allclose(bone_lengths(fit.joints.astype(float)), np.broadcast_to(lengths, (6, 51)), atol=1e-5)
    # closer to the noisy joints than the clean skeleton they came from, which also has those bones
    assert ((fit.joints - noisy) ** 2).sum() < ((clean - noisy) ** 2).sum()
    # lengths None: each bone's median over the frames
    own = fit_skeleton(noisy)
    np.testing.assert_allclose(own.lengths[0], np.median(bone_lengths(noisy), 0), atol=1e-12)


def test_motions_fitted_together_are_fitted_as_alone():
    a, la = _skeleton_motion(4, seed=5)
    b, lb = _skeleton_motion(3, seed=6)
    rng = np.random.default_rng(2)
    a, b = a + rng.normal(scale=0.01, size=a.shape), b + rng.normal(scale=0.01, size=b.shape)
    lengths = np.concatenate([np.broadcast_to(la, (4, 51)), np.broadcast_to(lb, (3, 51))])
    both = fit_skeleton(np.concatenate([a, b]), lengths)
    np.testing.assert_allclose(both.joints[:4], fit_skeleton(a, la).joints, atol=1e-7)
    np.testing.assert_allclose(both.joints[4:], fit_skeleton(b, lb).joints, atol=1e-7)
    assert both.converged


@pytest.mark.parametrize("joints, lengths, parents, match", [
    (np.zeros((4, 51, 3)), None, PARENTS, r"joints: expected shape \(T, 52, 3\)"),
    (np.full((2, 52, 3), np.nan), None, PARENTS, "joints: not finite"),
    (np.ones((2, 52, 3)), np.ones(50), PARENTS, r"lengths: expected shape \(51,\) or \(2, 51\)"),
    (np.ones((2, 52, 3)), -np.ones(51), PARENTS, "lengths: every bone length must be finite and > 0"),
    (np.ones((2, 3, 3)), None, np.array([-1, 2, 0]), "parents:"),
])
def test_bad_input_is_named(joints, lengths, parents, match):
    with pytest.raises(ValueError, match=match):
        fit_skeleton(joints, lengths, parents=parents)
