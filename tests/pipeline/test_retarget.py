"""Retargeting: kinematics, the SDF lookup, and whole pairs on the tiny dataset, including the
awkward cases (no contact, degenerate correspondence, divergence)."""

import dataclasses

import numpy as np
import pytest
import torch

from pipeline.correspondence.dense import CorrespondenceResult
from pipeline.objects import sample_sdf_grid
from pipeline.retarget import RetargetConfig, RetargetItem, correspondence_for, gate_reasons, retarget
from pipeline.retarget.config import ConfigError
from pipeline.retarget.dataset import load_dataset
from pipeline.retarget.kinematics import ARM, FINGERS, LEG, ROOT_MOVED, SIDES, Adjuster, leg_poles
from pipeline.retarget.optimise import sdf_lookup
from pipeline.skeleton import JOINT_INDEX, bone_lengths
from schemas.recipe import QualitySpec

FAST = RetargetConfig(iterations=60)


@pytest.fixture(scope="module")
def data(tiny_dataset):
    records, objects = load_dataset(tiny_dataset)
    return records, objects


def _identity(obj) -> CorrespondenceResult:
    n = len(obj.surface_points)
    return CorrespondenceResult(np.arange(n), obj.surface_points, obj.surface_normals, np.ones(n), np.eye(3))


def _pair(data, category):
    records, objects = data
    rec = next(r for r in records if r.object_category == category)
    src = objects[rec.object_id]
    tgt = next(o for o in objects.values() if o.category == category and o.object_id != rec.object_id)
    return rec, src, tgt


def test_adjuster_returns_the_source_at_zero_and_keeps_bone_lengths(data):
    rec = data[0][0]
    S = torch.tensor(rec.joints[None], dtype=torch.float64)
    adj = Adjuster(S, torch.tensor(leg_poles(rec.joints)[None]), 0.25, 0.15, 1.0, 0.5)
    p = adj.parameters(1, rec.num_frames)
    J0, _ = adj(p)
    assert np.abs(J0[0].numpy() - rec.joints).max() < 2e-3  # knees of straight legs may move < 2 mm
    assert np.abs(J0[0].numpy() - rec.joints)[:, [i for i in range(52) if i not in (4, 5)]].max() < 1e-9
    g = torch.Generator().manual_seed(0)
    p = {k: torch.randn(v.shape, generator=g, dtype=torch.float64) * 0.5 for k, v in p.items()}
    J1, stretch = adj(p)
    bl0, bl1 = bone_lengths(rec.joints), bone_lengths(J1[0].numpy())
    assert np.abs(bl1 - bl0).max() < 1e-6
    assert float(adj.root_offset(p).abs().max()) <= 0.25
    assert (stretch >= 0).all()


def _reference_pose(S, poles, p, bounds):
    """The adjusted pose written joint by joint and frame by frame in numpy (scipy's rotation
    vectors, the knee by the law of cosines): what the vectorised Adjuster must equal.
    S (T, 52, 3), poles (T, 2, 3), p the raw parameters of one pair (numpy) -> (T, 52, 3)."""
    from scipy.spatial.transform import Rotation

    root_h, root_v, arm_b, finger_b = bounds
    T = len(S)
    out = np.zeros_like(S)
    rot = lambda v: Rotation.from_rotvec(v).as_matrix()  # noqa: E731
    thigh = {s: np.linalg.norm(S[:, LEG[s][1]] - S[:, LEG[s][0]], axis=1).mean() for s in SIDES}
    shank = {s: np.linalg.norm(S[:, LEG[s][2]] - S[:, LEG[s][1]], axis=1).mean() for s in SIDES}
    for f in range(T):
        o = np.array([root_h, root_v, root_h]) * np.tanh(p["root"][f])
        for j in ROOT_MOVED:
            out[f, j] = S[f, j] + o
        for si, s in enumerate(SIDES):
            sh, el, wr = ARM[s]
            A = [rot(arm_b * np.tanh(p["arm"][f, si, k])) for k in range(3)]
            R1, R2, R3 = A[0], A[0] @ A[1], A[0] @ A[1] @ A[2]
            out[f, el] = out[f, sh] + R1 @ (S[f, el] - S[f, sh])
            out[f, wr] = out[f, el] + R2 @ (S[f, wr] - S[f, el])
            for fi, (k1, k2, k3) in enumerate(FINGERS[s]):
                R4 = R3 @ rot(finger_b * np.tanh(p["finger"][f, si, fi]))
                out[f, k1] = out[f, wr] + R3 @ (S[f, k1] - S[f, wr])
                out[f, k2] = out[f, k1] + R4 @ (S[f, k2] - S[f, k1])
                out[f, k3] = out[f, k2] + R4 @ (S[f, k3] - S[f, k2])
            hip, knee, ankle = LEG[s]
            a, b = thigh[s], shank[s]
            d_vec = S[f, ankle] - out[f, hip]
            d = np.linalg.norm(d_vec)
            reach = min(max(d, abs(a - b) + 1e-6), a + b - 1e-6)
            u = d_vec / d
            cos_hip = (a * a + reach * reach - b * b) / (2 * a * reach)
            side = poles[f, si] - (poles[f, si] @ u) * u
            side /= np.linalg.norm(side)
            out[f, knee] = out[f, hip] + a * (cos_hip * u + np.sqrt(max(1 - cos_hip ** 2, 0.0)) * side)
            out[f, ankle] = S[f, ankle] if d <= reach else out[f, hip] + reach * u
            foot = JOINT_INDEX[f"{s}_foot"]
            out[f, foot] = S[f, foot] + out[f, ankle] - S[f, ankle]
    return out


def test_adjuster_equals_the_joint_by_joint_reference(data):
    """Random parameters of two pairs at once (large enough to bend every chain and to stretch a
    leg out of reach): the vectorised pose equals the loop over joints and frames."""
    recs = data[0][:2]
    T = 12
    S = np.stack([r.joints[:T] for r in recs])
    poles = np.stack([leg_poles(r.joints[:T]) for r in recs])
    bounds = (0.15, 0.25, 1.0, 0.5)
    adj = Adjuster(torch.tensor(S), torch.tensor(poles), bounds[1], bounds[0], bounds[2], bounds[3])
    g = torch.Generator().manual_seed(3)
    p = {k: torch.randn(v.shape, generator=g, dtype=torch.float64) for k, v in adj.parameters(2, T).items()}
    p["root"][0, :3, 1] = 5.0  # the pelvis lifted by the whole bound: the legs cannot reach
    J, stretch = adj(p)
    assert float(stretch.max()) > 0.05  # the out-of-reach branch is exercised
    for i in range(2):
        want = _reference_pose(S[i], poles[i], {k: v[i].numpy() for k, v in p.items()}, bounds)
        np.testing.assert_allclose(J[i].numpy(), want, atol=1e-9)


def test_sdf_lookup_matches_the_numpy_grid(data):
    obj = next(iter(data[1].values()))
    rng = np.random.default_rng(0)
    lo, hi = obj.sdf_min, obj.sdf_max
    pts = rng.uniform(lo - 0.1, hi + 0.1, size=(500, 3))
    want = sample_sdf_grid(obj.sdf_grid, lo, hi, pts)
    got = sdf_lookup(torch.tensor(obj.sdf_grid[None], dtype=torch.float64), torch.tensor(lo[None], dtype=torch.float64),
                     torch.tensor(hi[None], dtype=torch.float64), torch.tensor(pts[None]))[0].numpy()
    assert np.allclose(got, want, atol=1e-6)


def test_identity_retarget_keeps_the_source(data):
    rec, src, _ = _pair(data, "box")
    res = retarget([RetargetItem(rec, src, src, _identity(src))], FAST)[0]
    m = res.record.quality.metrics
    assert res.accepted, res.record.quality.reject_reason
    assert m["ch_f1"] == pytest.approx(1.0)
    assert m["contact_distance_error"] < 2e-3
    assert np.abs(res.record.joints - rec.joints).max() < 0.02
    assert np.abs(res.record.obj_t - rec.obj_t).max() < 0.01
    assert res.record.provenance.kind == "augmented" and res.record.source_sequence_id == rec.sequence_id


@pytest.mark.parametrize("category", ["box", "mug"])
def test_a_real_pair_keeps_contacts_bones_and_ground(data, category):
    rec, src, tgt = _pair(data, category)
    res = retarget([RetargetItem(rec, src, tgt, correspondence_for(None, None, src, tgt))], RetargetConfig())[0]
    m = res.record.quality.metrics
    assert res.accepted, res.record.quality.reject_reason
    assert m["ch_f1"] >= 0.95 and m["bone_length_error"] < 1e-3
    assert m["penetration"] <= res.source_metrics["penetration"] + 0.002
    assert m["floating"] <= 0.011
    assert res.record.object_id == tgt.object_id
    losses = res.solution.losses
    assert losses["total"] < res.solution.initial_losses["total"]
    assert set(losses) >= {"con", "normal", "colli", "init", "acc", "ground", "support"}


def test_a_pair_without_contact_is_placed_by_the_ground_rule(data):
    rec, src, tgt = _pair(data, "box")
    far = dataclasses.replace(rec, obj_t=rec.obj_t * 0 + rec.obj_t[:1] * 0 + np.array([20.0, 0.0, 20.0]),
                              obj_R=np.repeat(np.eye(3)[None], rec.num_frames, 0),
                              quality=dataclasses.replace(rec.quality, metrics={}))
    res = retarget([RetargetItem(far, src, tgt, correspondence_for(None, None, src, tgt))], FAST)[0]
    assert res.contacts == 0
    low = (res.record.obj_R[:, 1, :] @ tgt.vertices.T.astype(float)).min(1) + res.record.obj_t[:, 1]
    assert np.abs(low).max() < 2e-3  # rests on the ground throughout, as the source did
    assert res.record.quality.metrics["floating"] == 0.0
    assert res.record.quality.metrics["ch_f1"] == 1.0  # no hand contact in both
    assert np.abs(res.record.joints - far.joints).max() < 0.01  # nothing to adjust for


def test_a_degenerate_correspondence_is_rejected_with_its_reason(data):
    rec, src, tgt = _pair(data, "box")
    n = len(src.surface_points)
    collapsed = CorrespondenceResult(np.zeros(n, int), tgt.surface_points[np.zeros(n, int)],
                                     tgt.surface_normals[np.zeros(n, int)], np.ones(n), np.eye(3))
    res = retarget([RetargetItem(rec, src, tgt, collapsed)], FAST)[0]
    assert not res.accepted and res.solution is None
    assert "degenerate correspondence" in res.record.quality.reject_reason
    assert res.record.num_frames == rec.num_frames  # kept, with its metrics
    assert res.record.quality.metrics["penetration"] is not None


def test_a_diverging_optimisation_is_stopped_and_rejected(data):
    rec, src, tgt = _pair(data, "box")
    corr = correspondence_for(None, None, src, tgt)
    ok, bad = retarget([RetargetItem(rec, src, tgt, corr)], FAST)[0], None
    bad = retarget([RetargetItem(rec, src, tgt, corr)], FAST, inject_lr=1e4)[0]
    assert ok.accepted
    assert not bad.accepted and "diverged" in bad.record.quality.reject_reason
    assert np.isfinite(bad.record.joints).all() and np.isfinite(bad.record.obj_t).all()


def _first(rec, n):
    """The record's first n frames (metrics cleared: they are measured again)."""
    per_frame = {k: getattr(rec, k)[:n] for k in ("joints", "hand_rot", "obj_R", "obj_t", "contacts", "foot_contacts")}
    return dataclasses.replace(rec, **per_frame, quality=dataclasses.replace(rec.quality, metrics={}))


def _same(x, y) -> bool:
    return (np.array_equal(x.record.joints, y.record.joints) and np.array_equal(x.record.obj_R, y.record.obj_R)
            and np.array_equal(x.record.obj_t, y.record.obj_t) and x.record.quality == y.record.quality)


@pytest.mark.slow
def test_a_result_is_the_same_bits_in_any_batch_of_its_frame_bucket(data, monkeypatch):
    """Pairs of three lengths of one frame bucket: each one's result alone equals its result in
    a batch with the others, bit for bit, also next to a pair whose loss is not finite (stopped as
    diverged at once) -- what lets the flows batch pairs without builds depending on the batching."""
    import pipeline.retarget.pairs as pairs_module
    from pipeline.retarget.optimise import FRAME_BUCKET, padded_frames, solve

    config = dataclasses.replace(FAST, iterations=30, min_iterations=10)
    top = padded_frames(min(r.num_frames for r in data[0]) - FRAME_BUCKET)
    lengths = (top, top - 3, top - FRAME_BUCKET + 1)
    assert len({padded_frames(n) for n in lengths}) == 1
    items = []
    for (rec, src, tgt), n in zip((_pair(data, "box"), _pair(data, "bottle"), _pair(data, "box")), lengths, strict=True):
        items.append(RetargetItem(_first(rec, n), src, tgt, correspondence_for(None, None, src, tgt)))
    problems = []
    monkeypatch.setattr(pairs_module, "solve", lambda ps, c, lr=None: problems.extend(ps) or solve(ps, c, lr))
    alone = [retarget([it], config)[0] for it in items]
    monkeypatch.undo()
    assert all(r.solution is not None and not r.solution.diverged for r in alone) and len(problems) == 3
    seen = []
    together = retarget(items, dataclasses.replace(config, batch_size=8), on_result=lambda i, r: seen.append(i))
    assert sorted(seen) == [0, 1, 2]
    for a, b in zip(alone, together, strict=True):
        assert _same(a, b)
    assert _same(retarget(items[:2], dataclasses.replace(config, batch_size=2))[1], alone[1])
    # a pair of another bucket is not batched with them (it would pad them)
    other = RetargetItem(_first(items[0].source, top + 1), items[0].source_object, items[0].target_object,
                         items[0].correspondence)
    assert _same(retarget([other, items[2]], dataclasses.replace(config, batch_size=8))[1], alone[2])
    # a partner whose loss is not finite is stopped at once; the others go on as alone
    broken = dataclasses.replace(problems[1], hull=np.full_like(problems[1].hull, np.nan))
    sols = solve([problems[0], broken, problems[2]], config)
    assert sols[1].diverged and "at iteration 0" in sols[1].diverged and np.isfinite(sols[1].joints).all()
    for n in (0, 2):
        assert np.array_equal(sols[n].joints, alone[n].solution.joints)
        assert np.array_equal(sols[n].obj_t, alone[n].solution.obj_t)


def test_loss_terms_of_a_padded_batch_equal_each_pair_alone(data, monkeypatch):
    """Two pairs of different lengths optimised together (the shorter padded): at the same
    perturbed parameters each pair's every term, its collision candidates included, equals the
    term of that pair alone -- the flattened row indices address each pair's own frames."""
    import pipeline.retarget.pairs as pairs_module
    from pipeline.retarget.optimise import TERMS, _Batch, _Objective

    problems = []

    class Captured(Exception):
        pass

    def capture(ps, config, inject_lr=None):
        problems.extend(ps)
        raise Captured

    monkeypatch.setattr(pairs_module, "solve", capture)
    a, b = _pair(data, "box"), _pair(data, "bottle")
    for r, s, t in (a, b):
        with pytest.raises(Captured):  # each pair's problem as the optimiser receives it
            retarget([RetargetItem(r, s, t, correspondence_for(None, None, s, t))], FAST)
    assert len(problems) == 2 and problems[0].num_frames != problems[1].num_frames
    g = torch.Generator().manual_seed(0)
    noise = []
    for p in problems:
        T = p.num_frames
        noise.append({"root": torch.randn(T, 3, generator=g), "arm": torch.randn(T, 2, 3, 3, generator=g),
                      "finger": torch.randn(T, 2, 5, 3, generator=g), "r6": 0.05 * torch.randn(T, 6, generator=g),
                      "t": 0.03 * torch.randn(T, 3, generator=g)})

    def terms(idx):
        batch = _Batch([problems[i] for i in idx])
        obj = _Objective(batch, FAST)
        v = obj.adjuster.parameters(batch.N, batch.T)
        v["r6"], v["t"] = batch.r6_0.clone(), batch.t0.clone()
        for n, i in enumerate(idx):
            T = problems[i].num_frames
            for k, x in noise[i].items():
                v[k][n, :T] += 0.3 * x if k in ("root", "arm", "finger") else x
        obj.refresh(v)
        return {k: x.numpy() for k, x in obj.terms(v).items()}, obj.cands

    both, cands = terms([0, 1])
    assert cands is not None and set(cands["n"].tolist()) == {0, 1}  # both pairs meet their capsules
    for n in range(2):
        alone, _ = terms([n])
        for k in TERMS:
            np.testing.assert_allclose(both[k][n], alone[k][0], rtol=2e-4, atol=1e-8, err_msg=k)


def test_gate_reasons_name_each_threshold():
    spec = QualitySpec()
    good = {"penetration": 0.001, "floating": 0.0, "ch_f1": 0.99, "contact_distance_error": 0.002,
            "bone_length_error": 0.0, "foot_skating": 0.0}
    assert gate_reasons(good, {"penetration": 0.0}, spec) == []
    bad = dict(good, penetration=0.009, ch_f1=0.5, bone_length_error=0.003)
    reasons = gate_reasons(bad, {"penetration": 0.0}, spec)
    assert any(r.startswith("penetration increase") for r in reasons)
    assert any(r.startswith("ch_f1 0.5") for r in reasons)
    assert any(r.startswith("bone_length_error") for r in reasons)
    assert gate_reasons(dict(good, ch_f1=None), {}, spec) == ["ch_f1 not measured"]
    # the y-up-only tilt check, off by default, on when a recipe sets max_tilt
    assert gate_reasons(dict(good, tilt=60.0), {"penetration": 0.0}, spec) == []
    assert gate_reasons(dict(good, tilt=60.0), {"penetration": 0.0}, QualitySpec(max_tilt=45.0)) == ["tilt 60 > 45"]
    # set down off a stable pose; never set down unheld (None) is not gated
    assert gate_reasons(dict(good, implausible_rest=0.5), {"penetration": 0.0}, spec) == ["implausible_rest 0.5 > 0.1"]
    assert gate_reasons(dict(good, implausible_rest=None), {"penetration": 0.0}, spec) == []
    # body collision against the source's: up to twice it, plus the slack
    src = {"penetration": 0.0, "body_penetration": 1e-4}
    assert gate_reasons(dict(good, body_penetration=2.4e-4), src, spec) == []
    assert gate_reasons(dict(good, body_penetration=2.6e-4), src, spec) == ["body_penetration increase 0.00016 > 0.00015"]
    assert gate_reasons(dict(good, body_penetration=9.0), {"penetration": 0.0}, spec) == []  # an older source: not measured


def test_config_validation_names_the_field():
    cfg = RetargetConfig.from_dict({"iterations": 10, "weights": {"con": 5}})
    assert cfg.iterations == 10 and cfg.weights.con == 5.0
    assert cfg.content_hash() != RetargetConfig().content_hash()
    for raw, field in (({"weights": {"conn": 1}}, "retarget.weights.conn"), ({"lr": -1}, "retarget.lr"),
                       ({"iterations": 1.5}, "retarget.iterations"), ({"speed": 1}, "retarget.speed"),
                       ({"weights": {"acc": float("nan")}}, "retarget.weights.acc")):
        with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
            RetargetConfig.from_dict(raw)


def test_bad_items_are_refused_naming_the_field(data):
    rec, src, tgt = _pair(data, "box")
    corr = correspondence_for(None, None, src, tgt)
    broken = dataclasses.replace(rec, joints=rec.joints[:, :50])
    with pytest.raises(ValueError, match=r"items\[0\]\.source\.joints"):
        retarget([RetargetItem(broken, src, tgt, corr)])
    with pytest.raises(ValueError, match=r"items\[0\]\.source_object"):
        retarget([RetargetItem(rec, tgt, tgt, corr)])


def test_torch_threads_blocks_overlapping_in_threads_keep_their_count():
    import threading

    from pipeline.torch_threads import torch_threads

    before = torch.get_num_threads()
    torch.set_num_threads(2)  # not 1 (as under the test workers): the blocks must change something
    seen, inside, release = [], threading.Event(), threading.Event()

    def worker():
        with torch_threads(1):
            inside.set()
            release.wait(5)
            seen.append(torch.get_num_threads())

    try:
        t = threading.Thread(target=worker)
        t.start()
        inside.wait(5)
        with torch_threads(1):
            pass  # leaving this block must not change the count the worker runs with
        release.set()
        t.join()
        assert seen == [1] and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_blas_limit_of_overlapping_blocks_holds_until_the_last_leaves(monkeypatch):
    """The BLAS limit is process-wide: a block that leaves first must not lift it under another
    still running (the sources jobs of a thread-pool runner); the last to leave restores it.
    (threadpoolctl replaced by a recorder: OpenBLAS may ignore a limit set from a second thread
    once the first has set one, so its own count cannot show the order of events.)"""
    import threading

    import threadpoolctl

    from pipeline.torch_threads import blas_threads

    events = []

    class Limit:
        def __init__(self, limits):
            events.append(("set", limits))

        def restore_original_limits(self):
            events.append(("restore",))

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.restore_original_limits()

    monkeypatch.setattr(threadpoolctl, "threadpool_limits", Limit)
    inside, release = threading.Event(), threading.Event()

    def worker():
        with blas_threads(1):
            inside.set()
            release.wait(5)
            events.append(("worker done",))

    t = threading.Thread(target=worker)
    t.start()
    inside.wait(5)
    with blas_threads(1):
        events.append(("main done",))
    release.set()
    t.join()
    assert events == [("set", 1), ("main done",), ("worker done",), ("restore",)]
    events.clear()
    with blas_threads(2):  # alone again: its own limit, restored on leaving
        pass
    assert events == [("set", 2), ("restore",)]


def test_near_term_keeps_near_hands_at_their_distance_and_far_hands_clear(data):
    """The ``near`` term against a numpy reference: hand joints near the source object keep their
    source distance, those farther than ``near_distance`` are held at least that far from the target
    (a larger target must not gain hand contacts the source did not have)."""
    from pipeline.contacts import MeshQuery
    from pipeline.retarget.contacts import source_contacts
    from pipeline.retarget.optimise import _Batch, _Objective
    from pipeline.retarget.pairs import build_problem
    from pipeline.skeleton import HAND_JOINTS

    rec, src, tgt = _pair(data, "box")
    sq, tq = MeshQuery(src.vertices, src.faces), MeshQuery(tgt.vertices, tgt.faces)
    item = RetargetItem(rec, src, tgt, correspondence_for(None, None, src, tgt))
    contacts = source_contacts(rec.joints, rec.obj_R, rec.obj_t, sq)
    problem, why = build_problem(item, contacts, sq, tq, FAST)
    assert why is None
    hand = np.zeros(52, bool)
    hand[[20, 21, *HAND_JOINTS]] = True
    d_src = contacts.distances
    far = hand[None] & ~contacts.mask() & (d_src >= FAST.near_distance)
    assert far.any() and problem.near_mask.any()
    np.testing.assert_array_equal(problem.clear_mask, far)
    b = _Batch([problem], dtype=torch.float64)
    obj = _Objective(b, FAST)
    v = obj.adjuster.parameters(1, b.T)
    v["r6"], v["t"] = b.r6_0.clone(), b.t0.clone()
    # as placed, then with the object's centre put on a far hand joint in every frame that has one
    centre = (tgt.vertices.min(0) + tgt.vertices.max(0)) / 2.0
    onto = b.t0.clone()
    for f in np.flatnonzero(far.any(1)):
        j = np.flatnonzero(far[f])[0]
        onto[0, f] = torch.as_tensor(rec.joints[f, j] - problem.init_R[f] @ centre)
    for moved in (False, True):
        v["t"] = onto if moved else b.t0.clone()
        got = float(obj.terms(v)["near"][0])
        T = rec.num_frames  # the batch is padded to a whole frame bucket
        R, t, J, _ = (x.detach().numpy()[0, :T] if torch.is_tensor(x) else x for x in obj.pose(v))
        local = np.einsum("tji,tmj->tmi", R, J - t[:, None])  # R^T (x - t)
        d = sample_sdf_grid(tgt.sdf_grid, tgt.sdf_min, tgt.sdf_max, local)
        want = (np.where(problem.near_mask, (d - problem.near_distance) ** 2, 0)
                + np.where(far, np.maximum(FAST.near_distance - d, 0) ** 2, 0)).sum() / rec.num_frames
        assert got == pytest.approx(want, rel=1e-5, abs=1e-9)
        if moved:
            clear_part = np.where(far, np.maximum(FAST.near_distance - d, 0) ** 2, 0).sum()
            assert clear_part > 0  # the shifted object reached hands that were far


def test_a_degenerate_fit_across_categories_falls_back_on_the_free_fit(data):
    """Across categories the upright fit can leave the contacts without counterpart (a chair
    carried by its back, onto a stool); retarget then tries the item's fallback fit once, and
    only within a category is a degenerate fit rejected outright."""
    from pipeline.retarget import pair_item

    records, objects = data
    rec = next(r for r in records if r.object_category == "chair")
    src = objects[rec.object_id]
    stool = next(o for o in objects.values() if o.category == "stool")
    n = len(src.surface_points)
    hopeless = CorrespondenceResult(np.zeros(n, int), np.repeat(stool.surface_points[:1], n, 0),
                                    np.repeat(stool.surface_normals[:1], n, 0), np.zeros(n), np.eye(3))
    called = []

    def fallback():
        called.append(1)
        return correspondence_for(None, None, src, stool, upright=False)

    res = retarget([RetargetItem(rec, src, stool, hopeless, fallback=fallback)], FAST)[0]
    assert called == [1]
    assert not any("degenerate" in r for r in res.reasons), res.reasons
    assert res.solution is not None
    # within a category the same fit is rejected, and no fallback is asked for
    box_rec, box, other = _pair(data, "box")
    m = len(box.surface_points)
    flat = CorrespondenceResult(np.zeros(m, int), np.repeat(other.surface_points[:1], m, 0),
                                np.repeat(other.surface_normals[:1], m, 0), np.zeros(m), np.eye(3))
    res = retarget([RetargetItem(box_rec, box, other, flat, fallback=fallback)], FAST)[0]
    assert called == [1] and any("degenerate" in r for r in res.reasons)
    # pair_item gives the fallback only across categories
    assert pair_item(rec, src, stool, None, None).fallback is not None
    assert pair_item(box_rec, box, other, None, None).fallback is None
