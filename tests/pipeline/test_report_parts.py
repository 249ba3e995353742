"""Report pieces against known answers and slow, obvious code: check statuses, observed values,
histogram counts, reject-reason keys, keyframes, the camera and the rasteriser."""

import numpy as np
import pytest

from pipeline.render import Camera, Scene, fit_camera, render
from pipeline.report.charts import histogram_counts, histogram_svg
from pipeline.report.checks import evaluate, observe, status_of, worst
from pipeline.report.build import _acceptance, keyframe_indices, worst_items
from pipeline.report.quality import quality_rows, reason_key
from schemas.checks import ChecksSpec


@pytest.mark.parametrize("observed, direction, warn, fail, status", [
    (0.95, "min", 0.9, 0.5, "pass"), (0.7, "min", 0.9, 0.5, "warn"), (0.4, "min", 0.9, 0.5, "fail"),
    (0.9, "min", 0.9, 0.5, "pass"),  # at the threshold: not below it
    (0.001, "max", 0.005, 0.02, "pass"), (0.01, "max", 0.005, 0.02, "warn"), (0.03, "max", 0.005, 0.02, "fail"),
    (0.03, "max", 0.005, None, "warn"), (0.03, "max", None, None, "pass"), (None, "max", 0.1, 0.2, "skip"),
    (float("nan"), "min", 0.1, 0.2, "skip"),
])
def test_status_of_known_answers(observed, direction, warn, fail, status):
    assert status_of(observed, direction, warn, fail) == status


def test_worst_status_orders_by_severity():
    assert worst([]) == "pass" and worst(["pass", "skip"]) == "skip"
    assert worst(["warn", "pass", "skip"]) == "warn" and worst(["warn", "fail", "pass"]) == "fail"


def _rows():
    rng = np.random.default_rng(0)
    rows = []
    for i in range(6):
        rows.append({"sequence_id": f"s{i}", "source_sequence_id": f"s{i}", "kind": "source", "category": "box",
                     "split": "test" if i == 5 else "train", "accepted": True, "penetration": float(rng.uniform(0, 0.01)), "floating": 0.0, "ch_f1": None})
    for i in range(20):
        cat = "box" if i % 2 else "mug"
        rows.append({"sequence_id": f"a{i}", "source_sequence_id": f"s{i % 6}", "kind": "augmented", "category": cat,
                     "split": "test" if i % 6 == 5 else "train", "accepted": bool(i % 5), "penetration": float(rng.uniform(0, 0.02)),
                     "floating": float(rng.uniform(0, 0.1)), "ch_f1": float(rng.uniform(0.8, 1))})
    return rows


def test_observed_values_equal_a_plain_recomputation():
    rows = _rows()
    obs = observe(rows, rejected_inputs=3)
    aug = [r for r in rows if r["kind"] == "augmented"]
    acc = [r for r in aug if r["accepted"]]
    assert obs["acceptance_rate"][0] == pytest.approx(len(acc) / len(aug))
    rate = {c: np.mean([r["accepted"] for r in aug if r["category"] == c]) for c in ("box", "mug")}
    assert obs["category_acceptance_rate"][0] == pytest.approx(min(rate.values()))
    assert obs["category_acceptance_rate"][1].startswith(min(rate, key=rate.get))
    assert obs["mean_ch_f1"][0] == pytest.approx(np.mean([r["ch_f1"] for r in acc]))
    src = {r["sequence_id"]: r["penetration"] for r in rows if r["kind"] == "source"}
    inc = np.mean([r["penetration"] - src[r["source_sequence_id"]] for r in acc])
    assert obs["mean_penetration_increase"][0] == pytest.approx(inc)
    assert obs["rejected_inputs"][0] == 3.0
    assert obs["empty_splits"][0] == 0.0
    # the one test source dropped, its augmented rows (a5, a11, a17) too: no test rows left
    no_test = [r for r in rows if r["split"] != "test"]
    assert observe(no_test, 0)["empty_splits"] == (1.0, "no test rows")
    assert observe([dict(r, accepted=False) for r in rows], 0)["empty_splits"] == (2.0, "no train and no test rows")
    assert observe([], 0)["empty_splits"][0] is None


def test_evaluate_turns_integrity_problems_into_fail_level_checks():
    results = {c.name: c for c in evaluate(_rows(), 0, ChecksSpec(), {"checksum": ["a: corrupt"], "values": []})}
    assert results["checksums"].status == "fail" and results["checksums"].detail == "a: corrupt"
    assert results["values"].status == "pass" and results["schema"].status == "pass"
    only_sources = [r for r in _rows() if r["kind"] == "source"]
    results = {c.name: c for c in evaluate(only_sources, 0, ChecksSpec(), {})}
    assert results["acceptance_rate"].status == "skip" and results["acceptance_rate"].observed is None


def test_histogram_counts_match_numpy():
    rng = np.random.default_rng(1)
    v = rng.normal(size=1000)
    ours = histogram_counts(v, 17, -1.5, 2.0)
    inside = v[(v >= -1.5) & (v <= 2.0)]
    ref, _ = np.histogram(inside, bins=17, range=(-1.5, 2.0))
    ref[0] += int((v < -1.5).sum())  # outside values are clipped into the end bins
    ref[-1] += int((v > 2.0).sum())
    np.testing.assert_array_equal(ours, ref)
    assert ours.sum() == len(v)
    svg = histogram_svg("x", {"source": list(v), "augmented": [None, float("nan")]}, threshold=2.5)
    assert svg.startswith("<svg") and "gate 2.5" in svg and "source (1000)" in svg and "augmented" not in svg


def test_reason_keys_and_quality_rows():
    assert reason_key("floating 0.054 > 0.05") == "floating"
    assert reason_key("degenerate correspondence: mean confidence < 0.05") == "degenerate correspondence"
    rows = _rows()
    table = {(r["category"], r["data"]): r for r in quality_rows(rows)}
    acc = [r for r in rows if r["kind"] == "augmented" and r["accepted"]]
    assert table[("all", "accepted")]["count"] == len(acc)
    assert table[("all", "accepted")]["floating"] == pytest.approx(np.mean([r["floating"] for r in acc]))
    assert table[("all", "source")]["ch_f1"] is None  # the source is the reference


def test_worst_items_are_the_extremes_of_accepted_rows():
    rows = _rows()
    w = worst_items(rows, per_metric=2)
    acc = [r for r in rows if r["kind"] == "augmented" and r["accepted"]]
    assert [it["value"] for it in w["ch_f1"]] == sorted(r["ch_f1"] for r in acc)[:2]
    assert [it["value"] for it in w["floating"]] == sorted((r["floating"] for r in acc), reverse=True)[:2]


def test_keyframes_spread_over_the_hand_contact_frames():
    c = np.zeros((100, 52), bool)
    c[40:61, 25] = True  # a left-hand joint touches in frames 40..60
    assert keyframe_indices(c, 4) == [40, 47, 53, 60]
    assert keyframe_indices(np.zeros((9, 52), bool), 3) == [0, 4, 8]  # no contact: the whole sequence


def test_camera_projects_the_target_to_the_centre_and_sees_what_it_frames():
    cam = Camera((0.0, 1.0, 5.0), (0.0, 1.0, 0.0), 40.0, 320, 240)
    px, depth = cam.project(np.array([[0.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 2.0, 0.0]]))
    np.testing.assert_allclose(px[0], [160, 120])
    np.testing.assert_allclose(depth, 5.0)
    focal = 120 / np.tan(np.radians(20))
    np.testing.assert_allclose(px[1], [160 + focal / 5, 120])  # +x is to the right
    np.testing.assert_allclose(px[2], [160, 120 - focal / 5])  # +y is up
    pts = np.random.default_rng(2).uniform([-1, 0, -2], [3, 2, 1], size=(200, 3))
    for az in (0, 35, 120, 250):
        cam = fit_camera(pts, 200, 120, azimuth=az)
        px, depth = cam.project(pts)
        assert (depth > 0).all() and (px >= 0).all() and (px[:, 0] <= 200).all() and (px[:, 1] <= 120).all()


def test_render_draws_the_object_and_the_skeleton():
    from pipeline.render import OBJECT, scene_points

    import trimesh

    box = trimesh.creation.box(extents=(0.4, 0.4, 0.4))
    verts = np.asarray(box.vertices) + [0.8, 0.2, 0.0]
    joints = np.zeros((52, 3))
    joints[:, 1] = np.linspace(0.0, 1.7, 52)  # a vertical line of joints
    for scene, want_object, want_body in ((Scene(None, verts, box.faces), True, False),
                                          (Scene(joints, None, None), False, True),
                                          (Scene(joints, verts, box.faces), True, True)):
        cam = fit_camera(scene_points([scene]), 160, 120)
        img = np.asarray(render(scene, cam)).astype(int)
        orange = (np.abs(img - np.asarray(OBJECT) * (img[..., :1] / max(OBJECT[0], 1))).sum(-1) < 40) & \
                 (img[..., 0] - img[..., 2] > 60)
        r, g, b = img[..., 0], img[..., 1], img[..., 2]
        bones = (b - r > 80) | ((r - g > 90) & (np.abs(g - b) < 25))  # the left (blue) and right (red) bones
        assert (orange.sum() > 100) == want_object
        assert (bones.sum() > 20) == want_body
    with pytest.raises(ValueError, match=r"scene\.joints: expected shape \(52, 3\)"):
        render(Scene(np.zeros((22, 3))), cam)
    # an open mesh seen from behind: no face turned to the camera, only the ground is drawn
    tri = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    for faces in ([[0, 1, 2]], [[0, 2, 1]]):
        img = np.asarray(render(Scene(None, tri, np.array(faces)), Camera((0.3, 0.3, -3.0), (0.3, 0.3, 0.0), 40, 80, 60)))
        assert img.shape == (60, 80, 3)


def test_code_version_ignores_modules_that_only_look_at_data(tmp_path):
    from pipeline.version import source_digest

    for rel in ("schemas/a.py", "pipeline/augment.py", "pipeline/report/page.py", "pipeline/viewer.py"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text("x = 1\n")
    base = source_digest(tmp_path)
    (tmp_path / "pipeline/report/page.py").write_text("x = 2\n")
    (tmp_path / "pipeline/viewer.py").write_text("x = 2\n")
    assert source_digest(tmp_path) == base  # a report change recomputes nothing
    (tmp_path / "pipeline/augment.py").write_text("x = 2\n")
    assert source_digest(tmp_path) != base


def test_viewer_sequence_validates_shapes_and_the_page_embeds_the_motion():
    import base64
    import json
    import re

    from pipeline.viewer import ViewerSequence, html_page, write_animation

    T = 5
    joints = np.random.default_rng(3).normal(size=(T, 52, 3))
    joints[..., 1] += 1.0
    with pytest.raises(ValueError, match=r"joints: expected shape \(T, 52, 3\)"):
        ViewerSequence(joints[:, :22], None, None, None, None)
    with pytest.raises(ValueError, match=r"obj_R: expected shape \(5, 3, 3\)"):
        ViewerSequence(joints, np.eye(3), np.zeros((T, 3)), np.zeros((4, 3)), np.zeros((2, 3), int))
    with pytest.raises(ValueError, match=r"contacts: expected shape \(5, 52\)"):
        ViewerSequence(joints, None, None, None, None, contacts=np.zeros((T, 22), bool))
    seq = ViewerSequence(joints, None, None, None, None, title="no object")  # a person alone is fine
    page = html_page(seq)
    data = json.loads(re.search(r'<script id="data" type="application/json">(.*?)</script>', page, re.S).group(1))
    np.testing.assert_array_equal(np.frombuffer(base64.b64decode(data["joints"]), np.float32).reshape(T, 52, 3),
                                  joints.astype(np.float32))
    assert data["T"] == T and data["verts"] is None and 'max="4"' in page
    with pytest.raises(ValueError, match=r"out: expected a file ending in one of \.html, \.gif, \.mp4"):
        write_animation(seq, "/tmp/x.webm")


def test_tilt_is_the_angle_between_vertical_lines():
    from pipeline.metrics import tilt_degrees
    from pipeline.rotation import rotation_about_axis, rotation_about_y

    T = 30
    src = rotation_about_y(np.linspace(0, 2, T))  # the source object turns about the vertical
    x, z = np.array([1.0, 0, 0]), np.array([0, 0, 1.0])
    assert tilt_degrees(src, rotation_about_y(np.linspace(1, 3, T))) == pytest.approx(0, abs=1e-5)
    flipped = rotation_about_axis(x, np.full(T, np.pi)) @ src  # upside down: the same vertical line
    assert tilt_degrees(src, flipped) == pytest.approx(0, abs=1e-5)
    side = rotation_about_axis(z, np.full(T, np.pi / 2)) @ src  # lying on its side
    assert tilt_degrees(src, side) == pytest.approx(90, abs=1e-5)
    leaning = rotation_about_axis(x, np.full(T, np.radians(30)))
    assert tilt_degrees(np.tile(np.eye(3), (T, 1, 1)), leaning) == pytest.approx(30, abs=1e-5)
    assert tilt_degrees(src[:10], side) == pytest.approx(90, abs=1e-5)  # the frames both have


def test_implausible_rest_rate_counts_accepted_rows_set_down_off_a_stable_pose():
    rows = [{"sequence_id": "s", "source_sequence_id": "s", "kind": "source", "category": "c", "accepted": True,
             "implausible_rest": 0.0}] + [
        {"sequence_id": f"a{i}", "source_sequence_id": "s", "kind": "augmented", "category": "c", "accepted": a,
         "implausible_rest": u} for i, (u, a) in enumerate([(0.0, True), (0.05, True), (None, True), (0.0, True),
                                                         (1.0, False)])]
    assert observe(rows, 0)["implausible_rest_rate"] == (pytest.approx(1 / 3), "1 of 3 rows resting unheld")
    never = [dict(r, implausible_rest=None) for r in rows]
    assert observe(never, 0)["implausible_rest_rate"][0] is None


def test_acceptance_by_category_pair_gives_the_accepted_rows_means():
    src = [{"sequence_id": "s1", "kind": "source", "category": "chair", "accepted": True},
           {"sequence_id": "s2", "kind": "source", "category": "stool", "accepted": True}]
    aug = [("s1", "stool", True, 0.9, 0.01, 0.1), ("s1", "stool", True, 1.0, 0.03, None),
           ("s1", "stool", False, 0.2, 0.5, 0.8), ("s1", "chair", True, 0.95, 0.002, 0.0),
           ("s2", "chair", False, 0.5, 0.1, 0.6)]
    rows = src + [{"sequence_id": f"a{i}", "source_sequence_id": s, "kind": "augmented", "category": c,
                   "accepted": a, "ch_f1": f, "contact_distance_error": e, "implausible_rest": t}
                  for i, (s, c, a, f, e, t) in enumerate(aug)]
    got = {(a["source_category"], a["target_category"]): a for a in _acceptance(rows)}
    assert set(got) == {("chair", "stool"), ("chair", "chair"), ("stool", "chair")}
    cs = got[("chair", "stool")]
    assert (cs["items"], cs["accepted"], cs["rejected"]) == (3, 2, 1)
    assert cs["ch_f1"] == pytest.approx(0.95) and cs["contact_distance_error"] == pytest.approx(0.02)
    assert cs["implausible_rest"] == pytest.approx(0.1)  # the row never at rest is left out, the rejected one too
    none = got[("stool", "chair")]
    assert none["accepted"] == 0 and none["ch_f1"] is None and none["implausible_rest"] is None


def test_the_failing_frame_is_the_one_that_shows_the_failure(tiny_dataset):
    """Known answers for each kind of reason: the deepest body overlap, the first floating frame,
    the first frame resting off a stable pose, the frame whose hand contacts differ most from the
    source's, else the first hand contact."""
    import trimesh

    from pipeline.report.build import failing_frame
    from pipeline.rotation import rotation_about_axis
    from pipeline.skeleton import HAND_JOINTS

    from pipeline.retarget.dataset import load_dataset

    T = 12
    first = load_dataset(tiny_dataset)[0][0].joints[0]  # one pose of a synthetic person, held still
    J = np.repeat((first - first[0] * [1.0, 0.0, 1.0])[None], T, 0)
    box = trimesh.creation.box((0.3, 0.3, 0.3)).subdivide().subdivide().subdivide()  # vertices over its faces
    v, f = np.asarray(box.vertices), np.asarray(box.faces)
    R = np.repeat(np.eye(3)[None], T, 0)
    t = np.tile([2.0, 0.15, 0.0], (T, 1))  # on the ground, 2 m away
    no = np.zeros((T, 52), bool)
    pelvis = J[0, 0]
    t_body = t.copy()
    t_body[7] = pelvis + [0.1, 0.0, 0.0]  # through the pelvis at frame 7, less deep at frame 8
    t_body[8] = pelvis + [0.25, 0.0, 0.0]
    for group in ("body_penetration increase", "penetration"):
        assert failing_frame(group, J, R, t_body, v, f, no) == 7
    t_up = t.copy()
    t_up[5:] += [0.0, 0.3, 0.0]  # lifted at frame 5, nobody holding it
    assert failing_frame("floating", J, R, t_up, v, f, no) == 5
    tilt = R.copy()
    tilt[3:] = rotation_about_axis(np.array([0.0, 0.0, 1.0]), np.radians(30.0))  # leaning on an edge
    t_tilt = t.copy()
    t_tilt[3:, 1] = -(tilt[3, 1, :] @ v.T).min()
    assert failing_frame("implausible_rest", J, tilt, t_tilt, v, f, no) == 3
    mine, theirs = no.copy(), no.copy()
    theirs[2:6, HAND_JOINTS[:5]] = True
    mine[2:6, HAND_JOINTS[:5]] = True
    mine[4, HAND_JOINTS[:5]] = False  # frame 4 lost five hand contacts, frame 9 gained two
    mine[9, HAND_JOINTS[:2]] = True
    assert failing_frame("ch_f1", J, R, t, v, f, mine, theirs) == 4
    assert failing_frame("contact_distance_error", J, R, t, v, f, mine, theirs) == 4
    assert failing_frame("degenerate correspondence", J, R, t, v, f, mine, theirs) == 2  # the first hand contact
    assert failing_frame("bone_length_error", J, R, t, v, f, no) == 0


def test_rejected_rows_are_grouped_by_reason_then_pair_and_shown_with_their_frame():
    from pipeline.report.build import rejected_items
    from pipeline.report.page import _rejected

    src = [{"sequence_id": f"s{c}", "kind": "source", "category": c, "accepted": True} for c in ("chair", "stool")]
    aug = [("a1", "schair", "stool", "body_penetration increase 0.001 > 0.0006"),
           ("a2", "sstool", "chair", "degenerate correspondence: mean confidence 0.047 < 0.05"),
           ("a3", "schair", "stool", "floating 0.07 > 0.05; body_penetration increase 0.002 > 0.001"),
           ("a4", "sstool", "chair", "body_penetration increase 0.0005 > 0.0004"),
           ("a5", "schair", "stool", "body_penetration increase 0.003 > 0.001"),
           ("a6", "schair", "chair", None)]
    rows = src + [{"sequence_id": i, "source_sequence_id": s, "kind": "augmented", "category": c,
                   "accepted": r is None, "reject_reason": r} for i, s, c, r in aug]
    items = rejected_items(rows)
    assert [(it["group"], it["source_category"], it["category"], it["sequence_id"]) for it in items] == [
        ("body_penetration increase", "chair", "stool", "a1"), ("body_penetration increase", "chair", "stool", "a5"),
        ("body_penetration increase", "stool", "chair", "a4"),
        ("degenerate correspondence", "stool", "chair", "a2"), ("floating", "chair", "stool", "a3")]
    items[0]["frame"] = 114
    html = _rejected(items, {"a1@114": '<div class="pic p0"></div>'})
    assert "Rejected rows (5)" in html
    assert html.index("body_penetration increase</b> · 3 rows") < html.index("degenerate correspondence</b> · 1 rows")
    assert html.index("chair → stool · 2") < html.index("stool → chair · 1")
    assert '<div class="pic p0"></div><div class="cap"><b>body_penetration increase 0.001 &gt; 0.0006</b> · frame 114' \
        in html
    assert "floating 0.07 &gt; 0.05; body_penetration increase 0.002 &gt; 0.001" in html  # every measure
    assert _rejected([], {}) == ""
