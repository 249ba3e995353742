"""Bounded, bone-length-preserving adjustments of a source motion, differentiable in torch.

The adjusted pose of a frame is built from the source pose by

- a root offset o (bounded per axis) that moves the pelvis, spine, head, collars and hips;
- per arm, rotations at the shoulder, elbow and wrist (axis-angle, each component bounded) that
  turn the upper arm, the forearm and the rigid hand in a chain, and per finger a rotation at its
  base that turns the finger;
- the legs re-solved by exact two-bone IK from the moved hips to the source ankles, with the knee
  on the source's side of the hip-ankle line, so the feet do not move (no new foot skating) --
  unless the pelvis rises beyond the legs' reach, when the feet follow (penalised by ``reach``).

Every bone keeps its source length: bones are source vectors turned by rotations, and the IK uses
the source thigh and shank lengths. With all parameters zero the source pose comes back.

Shapes: N pairs, T frames, 52 joints.
"""

from __future__ import annotations

import numpy as np
import torch

from ..rotation import axis_angle_to_matrix_torch
from ..skeleton import JOINT_INDEX as J

SIDES = ("left", "right")
ARM = {s: (J[f"{s}_shoulder"], J[f"{s}_elbow"], J[f"{s}_wrist"]) for s in SIDES}
LEG = {s: (J[f"{s}_hip"], J[f"{s}_knee"], J[f"{s}_ankle"]) for s in SIDES}
FINGER_NAMES = ("index", "middle", "pinky", "ring", "thumb")
FINGERS = {s: [(J[f"{s}_{f}1"], J[f"{s}_{f}2"], J[f"{s}_{f}3"]) for f in FINGER_NAMES] for s in SIDES}
# joints the root offset moves rigidly: everything but the legs below the hips and the arms
_ARM_AND_HAND = {j for s in SIDES for j in ARM[s][1:]} | {j for s in SIDES for f in FINGERS[s] for j in f}
_LEG_BELOW_HIP = {J[f"{s}_{n}"] for s in SIDES for n in ("knee", "ankle", "foot")}
ROOT_MOVED = np.array(sorted(set(range(52)) - _ARM_AND_HAND - _LEG_BELOW_HIP))


def leg_poles(source: np.ndarray) -> np.ndarray:
    """Unit direction (T, 2, 3) from the hip-ankle line to the knee in the source (left, right);
    for a straight leg, the body's forward direction."""
    S = np.asarray(source, dtype=np.float64)
    across = S[:, J["left_hip"]] - S[:, J["right_hip"]]
    fwd = np.cross(across, np.array([0.0, 1.0, 0.0]))
    fwd /= np.maximum(np.linalg.norm(fwd, axis=-1, keepdims=True), 1e-9)
    out = []
    for s in SIDES:
        h, k, a = (S[:, i] for i in LEG[s])
        u = (a - h) / np.maximum(np.linalg.norm(a - h, axis=-1, keepdims=True), 1e-9)
        v = (k - h) - np.sum((k - h) * u, -1, keepdims=True) * u
        n = np.linalg.norm(v, axis=-1, keepdims=True)
        v = np.where(n > 1e-4, v / np.maximum(n, 1e-12), fwd)
        out.append(v)
    return np.stack(out, 1)


class Adjuster:
    """Adjusted joints from bounded raw parameters, for a batch of source motions.

    source: (N, T, 52, 3) tensor; poles (N, T, 2, 3) from :func:`leg_poles`.

    Both arms, all ten fingers and both legs are solved together (a side axis of 2, a finger axis
    of 5), and the rotation chain is applied to the bone vectors from the fingertips inwards (each
    rotation turns every bone below it in one batched product) rather than multiplied out: a
    pose is a few dozen tensor operations, not a few per joint (each operation on the CPU costs
    tens of microseconds, mostly overhead, and the optimisation evaluates a pose every
    iteration)."""

    def __init__(self, source: torch.Tensor, poles: torch.Tensor, max_root_vertical: float,
                 max_root_horizontal: float, max_arm_angle: float, max_finger_angle: float):
        self.S = S = source
        self.poles = poles
        self.root_bound = torch.tensor([max_root_horizontal, max_root_vertical, max_root_horizontal],
                                       dtype=source.dtype)
        self.arm_bound = max_arm_angle
        self.finger_bound = max_finger_angle
        self.root_joints = S[..., ROOT_MOVED, :]  # (N, T, R, 3)
        sh, el, wr = (torch.as_tensor(_ARM_COLS[:, k]) for k in range(3))
        f1, f2, f3 = (torch.as_tensor(_FINGER_COLS[..., k]) for k in range(3))  # (2, 5) each
        # the source bones that the rotations turn: (N, T, 2, 3) per arm bone, (N, T, 2, 5, 3) per finger bone
        self.v_el = S[..., el, :] - S[..., sh, :]
        self.v_wr = S[..., wr, :] - S[..., el, :]
        self.v_f1 = S[..., f1, :] - S[..., wr, :][..., None, :]
        self.v_f23 = torch.stack([S[..., f2, :] - S[..., f1, :], S[..., f3, :] - S[..., f2, :]], -2)  # (N, T, 2, 5, 2, 3)
        hip, knee, ankle = (torch.as_tensor(_LEG_COLS[:, k]) for k in range(3))
        self.ankle = S[..., ankle, :]  # (N, T, 2, 3)
        self.foot_from_ankle = S[..., torch.as_tensor(_FOOT_COLS), :] - self.ankle
        self.leg_len = ((S[..., knee, :] - S[..., hip, :]).norm(dim=-1).mean(1, keepdim=True),
                        (S[..., ankle, :] - S[..., knee, :]).norm(dim=-1).mean(1, keepdim=True))  # (N, 1, 2) each
        # where the shoulders and hips sit among the root-moved joints
        where = {j: n for n, j in enumerate(ROOT_MOVED)}
        self._sh = torch.as_tensor([where[j] for j in _ARM_COLS[:, 0]])
        self._hip = torch.as_tensor([where[j] for j in _LEG_COLS[:, 0]])

    def parameters(self, N: int, T: int) -> dict[str, torch.Tensor]:
        """Zero raw parameters (the source pose): root (N, T, 3), arm (N, T, 2, 3, 3),
        finger (N, T, 2, 5, 3)."""
        z = dict(dtype=self.S.dtype)
        return {"root": torch.zeros(N, T, 3, **z), "arm": torch.zeros(N, T, 2, 3, 3, **z),
                "finger": torch.zeros(N, T, 2, 5, 3, **z)}

    def root_offset(self, p: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.root_bound * torch.tanh(p["root"])

    def __call__(self, p: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Adjusted joints (N, T, 52, 3) and the leg over-stretch (N, T, 2) in metres (0 when the
        IK reaches the source ankle)."""
        moved = self.root_joints + self.root_offset(p)[..., None, :]  # (N, T, R, 3)
        A = axis_angle_to_matrix_torch(self.arm_bound * torch.tanh(p["arm"]))  # (N, T, 2, 3, 3, 3)
        F = axis_angle_to_matrix_torch(self.finger_bound * torch.tanh(p["finger"]))  # (N, T, 2, 5, 3, 3)
        # the chain shoulder A0, elbow A1, wrist A2, finger base F, applied to bone vectors from
        # the fingertips inwards: a finger's outer bones are turned by A0 A1 A2 F, the bone from
        # the wrist to its base by A0 A1 A2, the forearm by A0 A1, the upper arm by A0
        N, T = moved.shape[:2]
        u = torch.cat([self.v_f1[..., None, :], _turn_rows(F, self.v_f23)], -2).reshape(N, T, 2, 15, 3)
        w = torch.cat([self.v_wr[..., None, :], _turn_rows(A[:, :, :, 2], u)], -2)  # (N, T, 2, 16, 3)
        z = torch.cat([self.v_el[..., None, :], _turn_rows(A[:, :, :, 1], w)], -2)  # (N, T, 2, 17, 3)
        Z = _turn_rows(A[:, :, :, 0], z)  # the world-frame bones: upper arm, forearm, 5 x 3 finger bones
        el = moved[..., self._sh, :] + Z[..., 0, :]  # (N, T, 2, 3)
        wr = el + Z[..., 1, :]
        fingers = wr[..., None, None, :] + Z[..., 2:, :].reshape(N, T, 2, 5, 3, 3).cumsum(-2)  # (N, T, 2, 5, 3, 3)
        knee, ankle, over = _two_bone(moved[..., self._hip, :], self.ankle, *self.leg_len, self.poles)
        foot = ankle + self.foot_from_ankle
        parts = [moved, el, wr, fingers.reshape(N, T, 30, 3), knee, ankle, foot]
        return torch.cat(parts, dim=-2)[..., _ORDER, :], over


# the joint of each column of the concatenation in Adjuster.__call__, and the permutation back
_ARM_COLS = np.array([ARM[s] for s in SIDES])  # (2, 3): shoulder, elbow, wrist
_FINGER_COLS = np.array([FINGERS[s] for s in SIDES])  # (2, 5, 3)
_LEG_COLS = np.array([LEG[s] for s in SIDES])  # (2, 3): hip, knee, ankle
_FOOT_COLS = np.array([J[f"{s}_foot"] for s in SIDES])
_CONCAT = np.concatenate([ROOT_MOVED, _ARM_COLS[:, 1], _ARM_COLS[:, 2], _FINGER_COLS.ravel(), _LEG_COLS[:, 1],
                          _LEG_COLS[:, 2], _FOOT_COLS])
assert sorted(_CONCAT.tolist()) == list(range(52)), "every joint exactly once"
_ORDER = torch.as_tensor(np.argsort(_CONCAT))


def _turn_rows(R: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """R (..., 3, 3) applied to each of the vectors v (..., K, 3) -> (..., K, 3): one batched
    matmul, which beats a broadcast multiply-and-sum (and its backward) once K vectors share a
    matrix."""
    return v @ R.transpose(-1, -2)


def _two_bone(root: torch.Tensor, target: torch.Tensor, a: torch.Tensor, b: torch.Tensor,
              pole: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Two-bone IK: chains of lengths a, b (N, 1, L) from root towards target (N, T, L, 3), bending
    to the side of ``pole`` (N, T, L, 3); L legs. Returns the middle joints, the end joints (the
    target, or the point of the root-target line at full reach when the target is too far) and
    how far each target was beyond reach (N, T, L). Both bones keep their lengths exactly."""
    d_vec = target - root
    d = d_vec.norm(dim=-1).clamp_min(1e-9)
    u = d_vec / d[..., None]
    reach = a + b
    dc = torch.minimum(torch.maximum(d, (a - b).abs() + 1e-6), reach - 1e-6)
    x = (a * a - b * b + dc * dc) / (2 * dc)
    y = (a * a - x * x).clamp_min(1e-12).sqrt()
    v = pole - (pole * u).sum(-1, keepdim=True) * u
    v = v / v.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    end = torch.where((d > dc)[..., None], root + dc[..., None] * u, target)
    return root + x[..., None] * u + y[..., None] * v, end, torch.relu(d - reach)
