"""The frame layout's canonical frame of reference and joints' layouts (light_model.frame): known
answers for the facing transform, the rigid move of every part of a frame and its inverse, the
joints as offsets from their parents and back, and windows of a dataset read in canonical frames
(and as offsets) with a normaliser measured on them."""

import json

import numpy as np
import pytest

from light_model.frame import (FRAME, JOINTS, OBJ_ROT6D, OBJ_TRANS, facing_transform, frame_features, frame_parts,
                               from_layout, to_layout, transform_frames, untransform_frames)
from pipeline.rotation import matrix_to_rot6d, rot6d_to_matrix
from pipeline.skeleton import JOINT_INDEX, PARENTS, bone_lengths


def _turn(theta: float) -> np.ndarray:
    """The turn about +y by theta: +z goes to (sin theta, 0, cos theta)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _pose_facing_z(rng) -> np.ndarray:
    """A pose (52, 3) facing +z at the origin: left joints at +x, right at -x."""
    j = rng.normal(scale=0.05, size=(52, 3))
    j[:, 1] += 1.0
    j[0] = [0.0, 0.95, 0.0]
    for name, x, y in (("left_hip", 0.1, 0.9), ("right_hip", -0.1, 0.9), ("left_shoulder", 0.18, 1.4),
                       ("right_shoulder", -0.18, 1.4)):
        j[JOINT_INDEX[name]] = [x, y, 0.0]
    return j


def test_a_pose_turned_and_moved_comes_back_to_the_origin_facing_z():
    rng = np.random.default_rng(0)
    j = _pose_facing_z(rng)
    for theta in (0.0, 0.7, -2.0, np.pi):
        moved = j @ _turn(theta).T + [2.0, 0.0, -3.0]
        R, o = facing_transform(moved)
        assert o == pytest.approx([2.0 + 0.0, 0.0, -3.0])  # the root's ground-plane point
        back = (moved - o) @ R.T
        np.testing.assert_allclose(back, j, atol=1e-9)  # exactly the pose facing +z at the origin
        assert R @ R.T == pytest.approx(np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)
    with pytest.raises(ValueError, match=r"joints: expected shape \(52, 3\)"):
        facing_transform(j[:22])


def test_every_part_of_a_frame_moves_rigidly_and_back():
    rng = np.random.default_rng(1)
    T = 5
    joints = rng.normal(size=(T, 52, 3))
    Robj = np.stack([_turn(a) @ np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
                     for a, b in rng.normal(size=(T, 2))])
    t = rng.normal(size=(T, 3))
    hand = np.abs(rng.normal(size=(T, 30)))
    frames = frame_features(joints, hand, matrix_to_rot6d(Robj), t).astype(np.float64)
    R, o = _turn(0.9), np.array([0.5, 0.0, -1.0])
    moved = transform_frames(frames, R, o)
    mj, mh, m6, mt = frame_parts(moved)
    np.testing.assert_allclose(mj, (joints - o) @ R.T, atol=1e-6)  # float32 frames
    np.testing.assert_allclose(mt, (t - o) @ R.T, atol=1e-6)
    np.testing.assert_allclose(rot6d_to_matrix(m6), R @ Robj, atol=1e-6)  # the object turned with the body
    np.testing.assert_allclose(mh, hand, atol=1e-6)  # the hand scalars do not move
    np.testing.assert_allclose(untransform_frames(moved, R, o), frames, atol=1e-12)
    assert moved.shape == (T, FRAME) and JOINTS.stop == OBJ_ROT6D.start - 30 and OBJ_TRANS.stop == FRAME


def test_canonical_windows_start_at_the_origin_facing_z_with_a_measured_normaliser(tiny_dataset):
    from light_model.data import WindowConfig, WindowDataset

    longest = max(r.num_frames for r in WindowDataset(tiny_dataset, WindowConfig(length=2, kinds="source")).rows)
    cfg = WindowConfig(length=longest, start="first", kinds="source", shuffle_groups=1)  # one window a row
    world = WindowDataset(tiny_dataset, cfg)
    canon = WindowDataset(tiny_dataset, WindowConfig(**{**cfg.__dict__, "frame": "canonical"}))
    world.set_epoch(0), canon.set_epoch(0)
    wins = []
    for i in range(len(canon)):
        a, b = world[i], canon[i]
        assert a["sequence_id"] == b["sequence_id"]
        raw = world.normaliser.denormalise(a["x"].numpy())[a["mask"].numpy()].astype(np.float64)
        c = canon.normaliser.denormalise(b["x"].numpy())[b["mask"].numpy()].astype(np.float64)
        first = c[0, JOINTS].reshape(52, 3)
        assert first[0, [0, 2]] == pytest.approx([0.0, 0.0], abs=1e-5)  # the root on the origin
        across = first[JOINT_INDEX["left_hip"]] - first[JOINT_INDEX["right_hip"]] \
            + first[JOINT_INDEX["left_shoulder"]] - first[JOINT_INDEX["right_shoulder"]]
        assert abs(across[2]) < 1e-4 * np.linalg.norm(across) + 1e-6 and across[0] > 0  # facing +z
        R, o = facing_transform(raw[0, JOINTS].reshape(52, 3))
        np.testing.assert_allclose(untransform_frames(c, R, o), raw, atol=2e-4)  # the same motion, moved
        wins.append(c)
    # the normaliser: mean and spread of the windows every half length (here: each row whole)
    every = np.concatenate(wins)
    assert canon.normaliser.mean == pytest.approx(every.mean(0), abs=1e-4)
    assert canon.normaliser.std == pytest.approx(np.maximum(every.std(0), 1e-3), abs=1e-4)
    assert float(np.std(every[:, 0])) < 0.5 * float(np.std(np.concatenate([world.normaliser.denormalise(
        world[i]["x"].numpy())[world[i]["mask"].numpy()] for i in range(len(world))])[:, 0]))
    with pytest.raises(ValueError, match="data.frame: must be one of"):
        WindowConfig(frame="body")


@pytest.mark.parametrize("frame,joints", [("world", "positions"), ("canonical", "positions"), ("canonical", "offsets"),
                                          ("world", "finger_offsets"), ("canonical", "hand_local"),
                                          ("canonical", "root_relative")])
def test_samples_of_a_canonical_model_are_placed_where_their_reference_rows_start(tiny_dataset, tmp_path, monkeypatch,
                                                                                    frame, joints):
    """A model of canonical frames samples at the origin facing +z; test-set samples are moved to
    where their reference row starts (a world model's are written as sampled). A stand-in sampler
    returns every joint at (0, 1, 0)."""
    from types import SimpleNamespace

    import torch

    import light_model.generate as G
    from light_model.checkpoint import load_run
    from light_model.config import train_config
    from light_model.train import train
    from pipeline.records import records_from_table
    from pipeline.shards.dataset import Dataset

    offsets = 0.05 if joints == "finger_offsets" else 0.0  # the bone-vector term, trained with one layout
    cfg = train_config("tiny", {"model": {"width": 32, "ff": 64}, "data": {"length": 24, "frame": frame, "joints": joints},
                                "optim": {"batch_size": 4, "warmup_steps": 1}, "loss": {"offsets": offsets},
                                "run": {"val_split": "auto", "ckpt_every": 100, "log_every": 1}})
    train(tiny_dataset, tmp_path / "run", cfg, steps=2, say=lambda m: None)
    run = load_run(tmp_path / "run")
    assert run.config.data.frame == frame and run.normaliser.joints == joints  # the layout travels in the checkpoint
    logged = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [("offsets" in m) for m in logged if m["kind"] == "train"] == [offsets > 0] * 2

    class Stand:
        def __init__(self, *args):
            pass

        def sample(self, cond, seeds):
            n, T = cond.frame_mask.shape
            f = np.zeros((T, FRAME), np.float32)
            f[:, JOINTS] = np.tile([0.0, 1.0, 0.0], 52)
            f[:, OBJ_ROT6D] = [1, 0, 0, 0, 1, 0]
            return SimpleNamespace(x0=torch.from_numpy(run.normaliser.normalise(f))[None].expand(n, T, FRAME), evaluations=0)

    monkeypatch.setattr(G, "Sampler", Stand)
    G.generate_for_dataset(run, str(tiny_dataset), tmp_path / "out", split="train", limit=3)
    rows = {r.sequence_id: r for r in records_from_table(Dataset.open(tiny_dataset).read("sequences"))}
    samples = records_from_table(Dataset.open(tmp_path / "out").read("sequences"))
    assert len(samples) == 3
    for s in samples:
        ref = rows[__import__("json").loads(s.provenance.generation)["reference"]]
        where = ref.joints[0, 0, [0, 2]] if frame == "canonical" else np.zeros(2)
        np.testing.assert_allclose(s.joints[:, :, [0, 2]], np.broadcast_to(where, s.joints[:, :, [0, 2]].shape), atol=1e-4)
        np.testing.assert_allclose(s.joints[:, :, 1], 1.0, atol=1e-4)


_LEFT_HAND, _RIGHT_HAND = range(22, 37), range(37, 52)  # the finger joints of each hand
_HAND_LOCAL = {**{j: JOINT_INDEX["left_wrist"] for j in _LEFT_HAND}, **{j: JOINT_INDEX["right_wrist"] for j in _RIGHT_HAND}}
_ROOT_RELATIVE = {**{j: JOINT_INDEX["pelvis"] for j in range(1, 22)}, **_HAND_LOCAL}


@pytest.mark.parametrize("joints,reference", [("offsets", {j: PARENTS[j] for j in range(1, 52)}),
                                              ("finger_offsets", {j: PARENTS[j] for j in range(22, 52)}),
                                              ("hand_local", _HAND_LOCAL), ("root_relative", _ROOT_RELATIVE)])
def test_offsets_are_each_joint_minus_its_reference_and_come_back_exactly(joints, reference):
    import torch

    rng = np.random.default_rng(3)
    frames = rng.normal(size=(2, 5, FRAME))
    off = to_layout(frames, joints)
    J, O = frames[..., JOINTS].reshape(2, 5, 52, 3), off[..., JOINTS].reshape(2, 5, 52, 3)
    for j in range(52):  # the slow way: one joint at a time
        want = J[..., j, :] - J[..., reference[j], :] if j in reference else J[..., j, :]
        np.testing.assert_allclose(O[..., j, :], want, atol=1e-12)
    np.testing.assert_array_equal(off[..., JOINTS.stop:], frames[..., JOINTS.stop:])  # hand scalars, object
    if joints in ("offsets", "finger_offsets"):  # offsets from parents: their norms are the bones' lengths
        bones = [j - 1 for j in reference]  # bone_lengths' order: bone b ends at joint b + 1
        np.testing.assert_allclose(np.linalg.norm(O[..., list(reference), :], axis=-1), bone_lengths(J)[..., bones],
                                   atol=1e-12)
    np.testing.assert_allclose(from_layout(off, joints), frames, atol=1e-12)
    t = torch.tensor(frames, dtype=torch.float32, requires_grad=True)
    back = from_layout(to_layout(t, joints), joints)
    np.testing.assert_allclose(back.detach().numpy(), frames, atol=1e-5)  # torch: the same, differentiable
    back.sum().backward()
    assert t.grad is not None and t.grad.shape == t.shape
    np.testing.assert_allclose(to_layout(t, joints).detach().numpy(), off, atol=1e-5)
    assert to_layout(frames, "positions") is frames and from_layout(frames, "positions") is frames
    with pytest.raises(ValueError, match="frames: expected"):
        to_layout(np.zeros((3, 194)), joints)
    with pytest.raises(ValueError, match="joints: must be one of"):
        to_layout(frames, "angles")


@pytest.mark.parametrize("frame,joints", [("world", "offsets"), ("canonical", "offsets"), ("canonical", "finger_offsets"),
                                          ("canonical", "hand_local"), ("world", "root_relative")])
def test_offset_windows_are_the_same_motions_with_a_normaliser_measured_on_offsets(tiny_dataset, frame, joints):
    from light_model.data import Normaliser, WindowConfig, WindowDataset

    longest = max(r.num_frames for r in WindowDataset(tiny_dataset, WindowConfig(length=2, kinds="source")).rows)
    cfg = WindowConfig(length=longest, start="first", kinds="source", shuffle_groups=1, frame=frame)
    pos = WindowDataset(tiny_dataset, cfg)
    off = WindowDataset(tiny_dataset, WindowConfig(**{**cfg.__dict__, "joints": joints}))
    assert off.normaliser.joints == joints and pos.normaliser.joints == "positions"
    pos.set_epoch(0), off.set_epoch(0)
    wins, positions = [], []
    for i in range(len(off)):
        a, b = pos[i], off[i]
        m = a["mask"].numpy()
        p = pos.normaliser.denormalise(a["x"].numpy())[m].astype(np.float64)
        np.testing.assert_allclose(off.normaliser.denormalise(b["x"].numpy())[m], p, atol=1e-4)  # the same motion
        wins.append(to_layout(p, joints))
        positions.append(p)
    every = np.concatenate(wins)
    assert off.normaliser.mean == pytest.approx(every.mean(0), abs=1e-4)
    assert off.normaliser.std == pytest.approx(np.maximum(every.std(0), 1e-3), abs=1e-4)
    # loss.offsets' scale: the spread of each bone vector over the same windows, whatever the layout
    from pipeline.skeleton import bone_vectors

    vectors = bone_vectors(np.concatenate(positions)[:, :156].reshape(-1, 52, 3))  # (frames, 51, 3)
    for d in (pos, off):
        np.testing.assert_allclose(d.bone_vector_spread(), np.maximum(vectors.std(0), 1e-3), atol=1e-4)
    with pytest.raises(ValueError, match=f"data.joints: '{joints}', but the normaliser given is of 'positions'"):
        WindowDataset(tiny_dataset, WindowConfig(**{**cfg.__dict__, "joints": joints}), pos.normaliser)
    with pytest.raises(ValueError, match="data.joints: must be one of"):
        WindowConfig(joints="angles")
    with pytest.raises(ValueError, match="normaliser joints: must be one of"):
        Normaliser(np.zeros(FRAME, np.float32), np.ones(FRAME, np.float32), "angles")
