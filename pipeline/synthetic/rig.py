"""A procedural 52-joint rig: body proportions, two-bone IK, hands built from curl angles.

Every joint is placed at a fixed distance from its parent (rigid offsets, exact two-bone IK, finger
chains built from unit directions), so bone lengths are constant over any motion by construction.

Hand frame convention: columns (f, n, b) with f the finger direction (wrist towards the middle
knuckle), n the palm normal (out of the palm, towards what the hand touches) and b = f x n. The
thumb side is +b for the right hand and -b for the left. Fingers flex towards +n.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..rotation import matrix_to_quat, quat_to_matrix, rotation_about_axis, rotation_about_y
from ..skeleton import NUM_JOINTS, PROPORTIONS, hand_rotation_scalars  # noqa: F401 (re-exported)

SKIN = 0.010  # metres from a finger/palm joint centre to the surface it touches
LEFT, RIGHT = 0, 1
SIDE_SIGN = np.array([+1.0, -1.0])  # +x is the body's left when facing +z


@dataclass(frozen=True)
class Body:
    """Segment lengths and rigid offsets of one synthetic person of standing height ``height``."""

    height: float
    thigh: float
    shank: float
    upper_arm: float
    forearm: float
    ankle_height: float
    torso: dict  # joint name -> offset from the pelvis in the upright torso frame
    hip: np.ndarray  # (3,) left hip offset from the pelvis (right mirrored)
    foot: np.ndarray  # (3,) foot joint offset from the ankle in the foot frame (forward = +z)
    palm: np.ndarray  # (4,) wrist -> knuckle length of index, middle, pinky, ring
    spread: np.ndarray  # (4,) knuckle offset towards the thumb side
    phalanx: np.ndarray  # (2,) proximal and middle phalanx lengths (fingers)
    thumb: np.ndarray  # (4,) thumb base along f, base towards thumb side, 2 phalanx lengths

    @property
    def leg(self) -> float:
        return self.thigh + self.shank

    @property
    def arm(self) -> float:
        return self.upper_arm + self.forearm

    @property
    def hand_length(self) -> float:
        return float(self.palm[1] + self.phalanx.sum() + 0.02 * self.height)

    @property
    def standing_pelvis(self) -> float:
        return self.ankle_height + 0.985 * self.leg - self.hip[1]


def make_body(height: float, rng: np.random.Generator | None = None) -> Body:
    """Body of standing ``height`` metres with Drillis & Contini proportions (FACTS §1), each
    segment jittered by up to +-3% when ``rng`` is given."""
    P = PROPORTIONS
    j = (lambda: 1.0 + rng.uniform(-0.03, 0.03)) if rng is not None else (lambda: 1.0)
    H = height
    hip = np.array([0.055 * H * j(), -0.045 * H, 0.0])
    torso = {
        "spine1": np.array([0, 0.060 * H * j(), -0.01 * H]),
        "spine2": np.array([0, 0.125 * H, -0.005 * H]),
        "spine3": np.array([0, 0.155 * H * j(), 0.0]),
        "neck": np.array([0, 0.280 * H * j(), -0.005 * H]),
        "head": np.array([0, 0.345 * H, 0.015 * H]),
    }
    collar_y = torso["spine3"][1] + 0.09 * H
    sh_x = P["shoulder_width"] / 2 * H * 0.78 * j()
    torso["left_collar"] = np.array([0.04 * H, collar_y, -0.005 * H])
    torso["left_shoulder"] = np.array([sh_x, collar_y + 0.02 * H, -0.01 * H])
    Lh = P["hand"] * H * j()
    return Body(
        height=H,
        thigh=P["thigh"] * H * j(),
        shank=P["shank"] * H * j(),
        upper_arm=P["upper_arm"] * H * j(),
        forearm=P["forearm"] * H * j(),
        ankle_height=P["ankle_height"] * H,
        torso=torso,
        hip=hip,
        foot=np.array([0.0, -(P["ankle_height"] * H - 0.012 * H), 0.10 * H]),
        palm=Lh * np.array([0.45, 0.45, 0.40, 0.43]),
        spread=Lh * np.array([0.10, 0.03, -0.12, -0.05]),
        phalanx=Lh * np.array([0.24, 0.15]),
        thumb=Lh * np.array([0.27, 0.18, 0.20, 0.15]),
    )


# --------------------------------------------------------------------------- IK


def two_bone(root: np.ndarray, target: np.ndarray, a: float, b: float, pole: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """Exact two-bone IK. root, target, pole (N, 3). Returns (middle joint (N, 3), end (N, 3)).

    The end reaches ``target`` when it lies within reach; otherwise it stops at the reachable point
    nearest to it on the line root -> target. |middle - root| = a, |end - middle| = b always.
    """
    d_vec = target - root
    d = np.linalg.norm(d_vec, axis=-1, keepdims=True)
    u = d_vec / np.maximum(d, 1e-9)
    d = np.clip(d, abs(a - b) + 1e-4, a + b - 1e-4)
    x = (a * a - b * b + d * d) / (2 * d)
    y = np.sqrt(np.maximum(a * a - x * x, 0.0))
    v = pole - np.sum(pole * u, -1, keepdims=True) * u
    vn = np.linalg.norm(v, axis=-1, keepdims=True)
    fallback = np.cross(u, np.array([1.0, 0.0, 0.0]))
    v = np.where(vn > 1e-6, v / np.maximum(vn, 1e-9), fallback / np.maximum(np.linalg.norm(fallback, axis=-1, keepdims=True), 1e-9))
    mid = root + u * x + v * y
    return mid, root + u * d


# --------------------------------------------------------------------------- hands

CURL_DIM = 4 * 2 + 3  # (theta1, theta2) for the four fingers, thumb (beta, curl1, curl2)


def flat_curls() -> np.ndarray:
    """Fingers straight and the thumb in the palm plane at 45 degrees: a flat palm on a face."""
    c = np.zeros(CURL_DIM)
    c[8] = np.pi / 4
    return c


def relaxed_curls() -> np.ndarray:
    c = np.zeros(CURL_DIM)
    c[0:8:2], c[1:8:2] = 0.35, 0.45
    c[8], c[9], c[10] = 0.6, 0.25, 0.25
    return c


def wrap_curls(body: Body, radius: float) -> tuple[np.ndarray, float]:
    """Curls that close the fingers on a cylinder of ``radius`` (metres) around the palm.

    The palm lies on a tangent plane of the cylinder, the wrist 0.6 palm-lengths before the tangent
    point along f. Returns (curls, wrist offset along f from the tangent point). Each finger's
    second and third joints land on the circle of radius ``radius + SKIN``.
    """
    rho = radius + SKIN
    back = 0.6 * body.palm[1]
    c = np.zeros(CURL_DIM)
    for i in range(4):
        x1 = body.palm[i] - back  # knuckle position along f from the tangent point
        k1 = np.array([x1, 0.0])
        centre = np.array([0.0, rho])  # the cylinder axis, towards +n
        e = k1 - centre
        re = np.linalg.norm(e)
        l1, l2 = body.phalanx
        kappa = (rho**2 - re**2 - l1**2) / (2 * l1)
        phi = np.arctan2(rho, x1)  # x1 cos(th) - rho sin(th) = re cos(th + phi)
        th1 = np.arccos(np.clip(kappa / re, -1, 1)) - phi
        if th1 < 0:
            th1 = -np.arccos(np.clip(kappa / re, -1, 1)) - phi + 2 * np.pi
        k2 = k1 + l1 * np.array([np.cos(th1), np.sin(th1)])
        # third joint: rotate k2 about the axis by the chord angle, in the wrapping sense
        gamma = 2 * np.arcsin(min(l2 / (2 * rho), 1.0))
        rel = k2 - centre
        ang = np.arctan2(rel[1], rel[0]) + gamma  # counter-clockwise: from +f towards +n
        k3 = centre + rho * np.array([np.cos(ang), np.sin(ang)])
        d = k3 - k2
        c[2 * i] = th1
        c[2 * i + 1] = np.arctan2(d[1], d[0]) - th1
    c[8] = np.pi / 2  # thumb along the cylinder axis
    return c, back


def hand_joints(body: Body, side: int, wrist: np.ndarray, frame: np.ndarray, curls: np.ndarray) -> np.ndarray:
    """Finger joints of one hand. wrist (N, 3), frame (N, 3, 3) columns (f, n, b), curls (N, 11).

    Returns (N, 15, 3) in skeleton order: index1..3, middle1..3, pinky1..3, ring1..3, thumb1..3.
    """
    f, n, b = frame[..., 0], frame[..., 1], frame[..., 2]
    thumb_side = b * (1.0 if side == RIGHT else -1.0)
    out = np.empty(wrist.shape[:-1] + (15, 3))
    l1, l2 = body.phalanx
    for i in range(4):
        t1, t2 = curls[..., 2 * i : 2 * i + 1], curls[..., 2 * i + 1 : 2 * i + 2]
        k1 = wrist + body.palm[i] * f + body.spread[i] * thumb_side
        k2 = k1 + l1 * (np.cos(t1) * f + np.sin(t1) * n)
        k3 = k2 + l2 * (np.cos(t1 + t2) * f + np.sin(t1 + t2) * n)
        out[..., 3 * i : 3 * i + 3, :] = np.stack([k1, k2, k3], -2)
    beta, c1, c2 = curls[..., 8:9], curls[..., 9:10], curls[..., 10:11]
    k1 = wrist + body.thumb[0] * f + body.thumb[1] * thumb_side
    base = np.cos(beta) * f + np.sin(beta) * thumb_side
    k2 = k1 + body.thumb[2] * (np.cos(c1) * base + np.sin(c1) * n)
    k3 = k2 + body.thumb[3] * (np.cos(c1 + c2) * base + np.sin(c1 + c2) * n)
    out[..., 12:15, :] = np.stack([k1, k2, k3], -2)
    return out


def frame_from(f: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Orthonormal hand frame (..., 3, 3) from a finger direction and an approximate palm normal."""
    f = f / np.maximum(np.linalg.norm(f, axis=-1, keepdims=True), 1e-9)
    n = n - np.sum(n * f, -1, keepdims=True) * f
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-9)
    return np.stack([f, n, np.cross(f, n)], -1)


def slerp_frames(A: np.ndarray, B: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Rotation interpolation. A, B (N, 3, 3), w (N,) in [0, 1] -> (N, 3, 3)."""
    qa, qb = matrix_to_quat(A), matrix_to_quat(B)
    dot = np.sum(qa * qb, -1, keepdims=True)
    qb = np.where(dot < 0, -qb, qb)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1, 1))
    w = w[:, None]
    small = theta < 1e-4
    s = np.sin(theta)
    wa = np.where(small, 1 - w, np.sin((1 - w) * theta) / np.where(small, 1, s))
    wb = np.where(small, w, np.sin(w * theta) / np.where(small, 1, s))
    return quat_to_matrix(wa * qa + wb * qb)


# --------------------------------------------------------------------------- whole body


def feasible_pelvis_height(body: Body, pelvis_xz: np.ndarray, yaw: np.ndarray, ankles: np.ndarray,
                           desired: np.ndarray) -> np.ndarray:
    """Highest pelvis height <= ``desired`` (T,) at which both legs reach their ankles (T, 2, 3)."""
    R = rotation_about_y(yaw)
    out = desired.copy()
    reach = 0.985 * body.leg
    for side in (LEFT, RIGHT):
        off = body.hip * np.array([SIDE_SIGN[side], 1.0, 1.0])
        hip_xz = np.stack([pelvis_xz[:, 0], np.zeros(len(yaw)), pelvis_xz[:, 1]], -1) + R @ off
        horiz = np.linalg.norm((hip_xz - ankles[:, side])[:, [0, 2]], axis=-1)
        top = ankles[:, side, 1] + np.sqrt(np.maximum(reach**2 - horiz**2, 0.0)) - off[1]
        out = np.minimum(out, top)
    return out


def pose(body: Body, pelvis: np.ndarray, yaw: np.ndarray, pitch: np.ndarray, ankles: np.ndarray,
         foot_yaw: np.ndarray, wrists: np.ndarray, hand_frames: np.ndarray, curls: np.ndarray
         ) -> tuple[np.ndarray, np.ndarray]:
    """Joint positions of the rig.

    pelvis (T, 3); yaw, pitch (T,) radians (pitch > 0 bends the torso forward); ankles (T, 2, 3);
    foot_yaw (T, 2); wrists (T, 2, 3) wrist targets; hand_frames (T, 2, 3, 3); curls (T, 2, 11).
    Returns joints (T, 52, 3) and the distance of each wrist from its target (T, 2).
    """
    T = len(yaw)
    J = np.zeros((T, NUM_JOINTS, 3))
    Ry = rotation_about_y(yaw)
    Rt = Ry @ rotation_about_axis(np.array([1.0, 0.0, 0.0]), pitch)
    J[:, 0] = pelvis
    names = {"spine1": 3, "spine2": 6, "spine3": 9, "neck": 12, "head": 15}
    for name, idx in names.items():
        J[:, idx] = pelvis + Rt @ body.torso[name]
    fwd = Ry @ np.array([0.0, 0.0, 1.0])
    wrist_err = np.zeros((T, 2))
    for side, (hip_i, knee_i, ank_i, foot_i, col_i, sh_i, el_i, wr_i) in enumerate(
        [(1, 4, 7, 10, 13, 16, 18, 20), (2, 5, 8, 11, 14, 17, 19, 21)]
    ):
        mirror = np.array([SIDE_SIGN[side], 1.0, 1.0])
        out = Ry @ np.array([SIDE_SIGN[side], 0.0, 0.0])
        J[:, hip_i] = pelvis + Ry @ (body.hip * mirror)
        knee, ank = two_bone(J[:, hip_i], ankles[:, side], body.thigh, body.shank,
                             fwd + 0.1 * out + np.array([0.0, 0.3, 0.0]))
        J[:, knee_i], J[:, ank_i] = knee, ank
        J[:, foot_i] = ank + rotation_about_y(foot_yaw[:, side]) @ body.foot
        J[:, col_i] = pelvis + Rt @ (body.torso["left_collar"] * mirror)
        J[:, sh_i] = pelvis + Rt @ (body.torso["left_shoulder"] * mirror)
        pole = -0.4 * fwd + 0.8 * out + np.array([0.0, -0.5, 0.0])
        elbow, wrist = two_bone(J[:, sh_i], wrists[:, side], body.upper_arm, body.forearm, pole)
        J[:, el_i], J[:, wr_i] = elbow, wrist
        wrist_err[:, side] = np.linalg.norm(wrist - wrists[:, side], axis=-1)
        first = 22 if side == LEFT else 37
        J[:, first : first + 15] = hand_joints(body, side, wrist, hand_frames[:, side], curls[:, side])
    return J, wrist_err


def free_hand_frame(elbow: np.ndarray, wrist: np.ndarray, yaw: np.ndarray, side: int) -> np.ndarray:
    """Relaxed hand frame: fingers continue the forearm, palm towards the body's midline."""
    out = rotation_about_y(yaw) @ np.array([SIDE_SIGN[side], 0.0, 0.0])
    return frame_from(wrist - elbow, -out)
