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

    source: (N, T, 52, 3) tensor; poles (N, T, 2, 3) from :func:`leg_poles`."""

    def __init__(self, source: torch.Tensor, poles: torch.Tensor, max_root_vertical: float,
                 max_root_horizontal: float, max_arm_angle: float, max_finger_angle: float):
        self.S = source
        self.poles = poles
        self.root_bound = torch.tensor([max_root_horizontal, max_root_vertical, max_root_horizontal],
                                       dtype=source.dtype)
        self.arm_bound = max_arm_angle
        self.finger_bound = max_finger_angle
        S = source
        self.leg_len = {s: ((S[..., LEG[s][1], :] - S[..., LEG[s][0], :]).norm(dim=-1).mean(1, keepdim=True),
                            (S[..., LEG[s][2], :] - S[..., LEG[s][1], :]).norm(dim=-1).mean(1, keepdim=True))
                        for s in SIDES}  # (N, 1) each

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
        S = self.S
        o = self.root_offset(p)
        cols = [None] * 52
        moved = S[..., ROOT_MOVED, :] + o[..., None, :]
        for n, j in enumerate(ROOT_MOVED):
            cols[j] = moved[..., n, :]
        arm = axis_angle_to_matrix_torch(self.arm_bound * torch.tanh(p["arm"]))  # (N, T, 2, 3, 3, 3)
        fing = axis_angle_to_matrix_torch(self.finger_bound * torch.tanh(p["finger"]))  # (N, T, 2, 5, 3, 3)
        for si, s in enumerate(SIDES):
            sh, el, wr = ARM[s]
            R1 = arm[:, :, si, 0]
            R2 = R1 @ arm[:, :, si, 1]
            R3 = R2 @ arm[:, :, si, 2]
            cols[el] = cols[sh] + _turn(R1, S[..., el, :] - S[..., sh, :])
            cols[wr] = cols[el] + _turn(R2, S[..., wr, :] - S[..., el, :])
            for fi, (k1, k2, k3) in enumerate(FINGERS[s]):
                R4 = R3 @ fing[:, :, si, fi]
                cols[k1] = cols[wr] + _turn(R3, S[..., k1, :] - S[..., wr, :])
                cols[k2] = cols[k1] + _turn(R4, S[..., k2, :] - S[..., k1, :])
                cols[k3] = cols[k2] + _turn(R4, S[..., k3, :] - S[..., k2, :])
        stretch = []
        for si, s in enumerate(SIDES):
            hip, knee, ankle = LEG[s]
            foot = J[f"{s}_foot"]
            L1, L2 = self.leg_len[s]
            cols[knee], cols[ankle], over = _two_bone(cols[hip], S[..., ankle, :], L1, L2, self.poles[:, :, si])
            cols[foot] = S[..., foot, :] + (cols[ankle] - S[..., ankle, :])
            stretch.append(over)
        return torch.stack(cols, dim=-2), torch.stack(stretch, -1)


def _turn(R: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """R (..., 3, 3) applied to v (..., 3)."""
    return (R @ v[..., None])[..., 0]


def _two_bone(root: torch.Tensor, target: torch.Tensor, a: torch.Tensor, b: torch.Tensor,
              pole: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Two-bone IK: a chain of lengths a, b (N, 1) from root towards target (N, T, 3), bending to
    the side of ``pole``. Returns the middle joint, the end joint (the target, or the point of
    the root-target line at full reach when the target is too far) and how far the target was
    beyond reach (N, T). Both bones keep their lengths exactly."""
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
