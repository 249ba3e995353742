"""A made-up SMPL-H model file for tests, and the T-posed figure it is built on.

Never real model data: the arrays are invented (a T-posed stick figure, random shape directions,
zero pose correctives). Only the file format and the vertex count are SMPL-H's: smplx picks extra
"joints" (nose, toes, fingertips) at fixed SMPL-H vertex indices up to 6787, so the template needs
6890 vertices. Needs numpy only (smplx reads the files).
"""

import pickle

import numpy as np

from pipeline.skeleton import JOINT_INDEX, PARENTS

V = 6890
NUM_BETAS = 10


def _rest_joints() -> np.ndarray:
    """(52, 3) a T-posed figure, y up, facing +z, its left side at +x, pelvis 0.95 m high."""
    body = {
        "pelvis": (0, 0.95, 0), "left_hip": (0.09, 0.87, 0), "right_hip": (-0.09, 0.87, 0),
        "spine1": (0, 1.05, 0), "left_knee": (0.09, 0.50, 0.01), "right_knee": (-0.09, 0.50, 0.01),
        "spine2": (0, 1.18, 0), "left_ankle": (0.09, 0.08, -0.02), "right_ankle": (-0.09, 0.08, -0.02),
        "spine3": (0, 1.30, 0), "left_foot": (0.10, 0.02, 0.11), "right_foot": (-0.10, 0.02, 0.11),
        "neck": (0, 1.50, 0), "left_collar": (0.07, 1.43, 0), "right_collar": (-0.07, 1.43, 0),
        "head": (0, 1.63, 0.02), "left_shoulder": (0.18, 1.42, 0), "right_shoulder": (-0.18, 1.42, 0),
        "left_elbow": (0.45, 1.42, 0), "right_elbow": (-0.45, 1.42, 0),
        "left_wrist": (0.70, 1.42, 0), "right_wrist": (-0.70, 1.42, 0),
    }
    J = np.zeros((52, 3))
    for name, p in body.items():
        J[JOINT_INDEX[name]] = p
    across = {"index": 0.03, "middle": 0.01, "ring": -0.01, "pinky": -0.03, "thumb": 0.045}
    for side, s in (("left", 1.0), ("right", -1.0)):
        wrist = J[JOINT_INDEX[f"{side}_wrist"]]
        for finger, dz in across.items():
            for k in (1, 2, 3):
                start = 0.03 if finger == "thumb" else 0.08
                J[JOINT_INDEX[f"{side}_{finger}{k}"]] = wrist + [s * (start + 0.028 * (k - 1)), -0.01 * (finger == "thumb"), dz]
    return J


REST = _rest_joints()


def _faces(owner: np.ndarray) -> np.ndarray:
    """Triangles within each joint's cloud of vertices (a small blob per joint when drawn)."""
    out = []
    for j in range(52):
        mine = np.flatnonzero(owner == j)
        n = len(mine) - 2
        out.append(np.stack([mine[:n], mine[1:n + 1], mine[2:n + 2]], 1))
    return np.concatenate(out).astype(np.int64)


def made_up_model(seed: int = 0) -> dict:
    """The arrays of an SMPL-H model file, invented: every vertex belongs rigidly to one joint (a
    cloud of ~130 vertices centred on it), the joint regressor averages each cloud."""
    rng = np.random.default_rng(seed)
    owner = np.arange(V) % 52
    offsets = rng.normal(scale=0.01, size=(V, 3))
    for j in range(52):
        offsets[owner == j] -= offsets[owner == j].mean(0)
    v_template = REST[owner] + offsets
    J_regressor = np.zeros((52, V))
    J_regressor[owner, np.arange(V)] = 1.0
    J_regressor /= J_regressor.sum(1, keepdims=True)
    weights = np.zeros((V, 52))
    weights[np.arange(V), owner] = 1.0
    parents = PARENTS.astype(np.int64).copy()
    parents[0] = 4294967295  # as in the released files; smplx sets the root's parent to -1
    return {
        "v_template": v_template,
        # each joint's cloud moves with its joint (as a body's surface does with its skeleton)
        "shapedirs": rng.normal(scale=0.002, size=(52, 3, NUM_BETAS))[owner] + rng.normal(scale=0.001, size=(V, 3, NUM_BETAS)),
        "posedirs": np.zeros((V, 3, 51 * 9), dtype=np.float32),
        "J_regressor": J_regressor,
        "weights": weights,
        "kintree_table": np.stack([parents, np.arange(52)]),
        "f": _faces(owner),
        # the PCA-hand variant's arrays (smplx reads them whatever use_pca is); a non-flat hand mean
        # so that reading poses relative to it would show
        "hands_componentsl": np.eye(45), "hands_componentsr": np.eye(45),
        "hands_meanl": np.full(45, 0.2), "hands_meanr": np.full(45, -0.2),
    }


def write_smplh_model(folder, gender: str = "neutral", ext: str = "npz", seed: int = 0) -> dict:
    """Write the made-up model as ``folder/smplh/SMPLH_<GENDER>.<ext>`` (the layout smplx.create
    expects); returns its arrays."""
    arrays = made_up_model(seed)
    (folder / "smplh").mkdir(parents=True, exist_ok=True)
    path = folder / "smplh" / f"SMPLH_{gender.upper()}.{ext}"
    if ext == "npz":
        np.savez_compressed(path, **arrays)
    else:
        with open(path, "wb") as fh:
            pickle.dump(arrays, fh)
    return arrays


def descendants(j: int) -> set[int]:
    out, changed = {j}, True
    while changed:
        changed = False
        for k in range(52):
            if k not in out and PARENTS[k] in out:
                out.add(k)
                changed = True
    return out - {j}


def walk(T: int, fps: float = 30.0, lean_degrees: float = 0.0) -> np.ndarray:
    """(T, 52, 3) the T-posed figure gliding along +z at 1 m/s with a little sway, y up; leaning
    forward by ``lean_degrees`` about its feet."""
    t = np.arange(T)[:, None] / fps
    a = np.radians(lean_degrees)
    lean = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    J = np.repeat((REST @ lean.T)[None], T, 0)
    J[..., 2] += t * 1.0
    J[..., 0] += 0.03 * np.sin(2 * np.pi * t)
    return J
