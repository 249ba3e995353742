"""Procedural human-object interaction sequences on the 52-joint skeleton (the embedded default data).

An interaction is written as a *program*: per-frame controls (root path, pelvis drop, torso pitch,
object pose, how strongly each hand holds its grip). :func:`realise` turns a program into joints
with the rig of :mod:`.rig`: footsteps planned so that a planted foot never slides, exact two-bone
IK for legs and arms, and hands built from curl angles that close the fingers on the object.

Each realised sequence is checked (bone lengths, penetration, floating object, hands on their grips)
and a failed draw is redrawn, so every sequence this module returns meets those checks.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..contacts import MeshQuery, contact_labels, foot_contacts, joint_object_distances
from ..metrics import lowest_point
from ..rotation import rotation_about_axis, rotation_about_y
from ..skeleton import HAND_JOINTS, bone_lengths
from . import rig
from .captions import captions
from .rig import LEFT, RIGHT, SIDE_SIGN, SKIN, Body
from .shapes import ShapeInstance

FPS = 30
ACTIONS = {
    "lift_carry": ("box",),
    "push": ("box", "table"),
    "sit": ("chair", "stool"),
    "drink": ("bottle", "mug"),
    "pour": ("bottle",),
    "carry_furniture": ("chair", "stool"),
}
MAX_PENETRATION = 0.009  # metres any joint may be inside the object (the brief asks < 1 cm)
BODY_CLEARANCE = 0.05  # metres body (non-hand) joints keep from the object at planned poses
REACH_MARGIN = 0.92  # planned grips lie within this fraction of the arm's length from the shoulder
APPROACH = 0.12  # metres off the surface where a hand turns to its grip before moving in
RETREAT = 1.0  # hand lengths the pre-grip pose is pulled back against the finger direction


class Infeasible(Exception):
    """This draw of an interaction cannot be realised; draw again."""


@dataclass(frozen=True)
class Grip:
    """A hand placement in the object's mesh frame."""

    wrist: np.ndarray  # (3,)
    frame: np.ndarray  # (3, 3) hand frame columns (f, n, b)
    curls: np.ndarray  # (11,)
    approach: np.ndarray  # (3,) offset of the pre-grip wrist from ``wrist``, object frame
    lead: str = "y"  # on the way to the pre-grip, move the height ("y") or the ground-plane
    # position ("xz") first; releasing retraces the path backwards


@dataclass
class Program:
    """Per-frame controls of one interaction, T frames."""

    root_xz: np.ndarray  # (T, 2)
    yaw: np.ndarray  # (T,)
    drop: np.ndarray  # (T,) pelvis lowering from standing, metres
    pitch: np.ndarray  # (T,) torso pitch, radians
    obj_R: np.ndarray  # (T, 3, 3)
    obj_t: np.ndarray  # (T, 3)
    weight: np.ndarray  # (T, 2) grip weight of left, right hand
    grips: list  # [Grip | None, Grip | None]
    feet_lock: np.ndarray  # (T,) no new steps while True
    pelvis_override: np.ndarray | None = None  # (T, 3) absolute pelvis target (sitting), blended by...
    override_weight: np.ndarray | None = None  # (T,)
    details: dict = field(default_factory=dict)


@dataclass
class SyntheticSequence:
    """One realised sequence (T frames at 30 fps, y up, metres)."""

    action: str
    texts: list[str]
    height: float
    joints: np.ndarray  # (T, 52, 3)
    hand_rot: np.ndarray  # (T, 30)
    obj_R: np.ndarray  # (T, 3, 3)
    obj_t: np.ndarray  # (T, 3)
    contacts: np.ndarray  # (T, 52) bool
    foot_contacts: np.ndarray  # (T, 4) bool
    penetration: float  # max depth of any joint inside the object, metres


# --------------------------------------------------------------------------- time helpers


def keys(T: int, points: list[tuple[int, object]]) -> np.ndarray:
    """Piecewise smoothstep interpolation through (frame, value) keys, constant outside them.

    Values may be scalars or arrays; returns (T, *value.shape).
    """
    frames = np.array([p[0] for p in points], dtype=float)
    vals = np.stack([np.asarray(p[1], dtype=float) for p in points])
    t = np.arange(T, dtype=float)
    idx = np.clip(np.searchsorted(frames, t, side="right") - 1, 0, len(frames) - 1)
    nxt = np.minimum(idx + 1, len(frames) - 1)
    span = np.maximum(frames[nxt] - frames[idx], 1e-9)
    u = np.clip((t - frames[idx]) / span, 0, 1)
    u = np.where(nxt == idx, 0.0, u)
    s = u * u * (3 - 2 * u)
    s = s.reshape((T,) + (1,) * (vals.ndim - 1))
    return vals[idx] + (vals[nxt] - vals[idx]) * s


class Timeline:
    """Consecutive named phases; ``at(name)`` gives the (start, end) frames of a phase."""

    def __init__(self):
        self.t = 0
        self.marks: dict[str, tuple[int, int]] = {}

    def add(self, name: str, seconds: float) -> "Timeline":
        n = max(2, int(round(seconds * FPS)))
        self.marks[name] = (self.t, self.t + n)
        self.t += n
        return self

    def at(self, name: str) -> tuple[int, int]:
        return self.marks[name]


def walk_path(T: int, start: int, end: int, distance: float, turn: float, yaw0: float = 0.0,
              origin=(0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Root path walking ``distance`` metres while turning by ``turn`` radians between two frames.

    Returns root_xz (T, 2) and yaw (T,)."""
    s = keys(T, [(start, 0.0), (end, 1.0)])
    yaw = yaw0 + turn * s
    ds = np.diff(s, prepend=0.0) * distance
    heading = np.stack([np.sin(yaw), np.cos(yaw)], -1)
    return np.asarray(origin) + np.cumsum(ds[:, None] * heading, 0), yaw


def root_pose(root_xz: np.ndarray, yaw: np.ndarray, R_off: np.ndarray, t_off: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """An object pose fixed in the root frame: (T, 3, 3), (T, 3)."""
    Ry = rotation_about_y(yaw)
    base = np.stack([root_xz[:, 0], np.zeros(len(yaw)), root_xz[:, 1]], -1)
    return Ry @ R_off, base + Ry @ t_off


def blend_pose(Ra, ta, Rb, tb, w, vertical: str = "") -> tuple[np.ndarray, np.ndarray]:
    """Interpolate two pose tracks (T, 3, 3), (T, 3) with weights w (T,) from a to b.

    ``vertical="first"`` moves the height in the first 60% of the blend and the ground-plane
    position in the last 60% (lifting clear of the knees before pulling in); ``"last"`` the reverse
    (moving out before lowering)."""
    if not vertical:
        return rig.slerp_frames(Ra, Rb, w), ta + (tb - ta) * w[:, None]
    early, late = np.clip(w / 0.6, 0, 1), np.clip((w - 0.4) / 0.6, 0, 1)
    wy, wxz = (early, late) if vertical == "first" else (late, early)
    wt = np.stack([wxz, wy, wxz], -1)
    return rig.slerp_frames(Ra, Rb, w), ta + (tb - ta) * wt


# --------------------------------------------------------------------------- footsteps


def plan_feet(body: Body, root_xz: np.ndarray, yaw: np.ndarray, lock: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """Footsteps that follow the root: a foot is planted (fixed) until it lags its ideal place
    under the body by more than 6 cm or 17 degrees, then swings for 0.4 s to where that place will
    be when it lands. One foot swings at a time; none starts while ``lock``.

    Returns ankles (T, 2, 3) and foot yaw (T, 2).
    """
    T = len(yaw)
    swing_n = int(round(0.4 * FPS))
    R = rotation_about_y(yaw)
    offs = [np.array([SIDE_SIGN[s] * body.hip[0] * 0.95, 0.0, 0.0]) for s in (LEFT, RIGHT)]
    base = np.stack([root_xz[:, 0], np.full(T, body.ankle_height), root_xz[:, 1]], -1)
    ideal = np.stack([base + R @ o for o in offs], 1)  # (T, 2, 3)
    planted = ideal[0].copy()
    pyaw = np.array([yaw[0], yaw[0]])
    ankles = np.zeros((T, 2, 3))
    fyaw = np.zeros((T, 2))
    swing = None
    last = RIGHT
    for t in range(T):
        if swing is None and not lock[t]:
            err = np.linalg.norm((planted - ideal[t])[:, [0, 2]], axis=1) + 0.2 * np.abs(pyaw - yaw[t])
            side = 1 - last if err[1 - last] > 0.06 else int(np.argmax(err))
            if err[side] > 0.06:
                te = min(t + swing_n, T - 1)
                swing = (side, t, planted[side].copy(), ideal[te, side].copy(), pyaw[side], yaw[te])
        for s in (LEFT, RIGHT):
            if swing is not None and swing[0] == s:
                _, t0, a, b, ya, yb = swing
                u = min((t - t0) / swing_n, 1.0)
                e = u * u * (3 - 2 * u)
                pos = a + (b - a) * e
                pos[1] += 0.07 * np.sin(np.pi * u)
                ankles[t, s], fyaw[t, s] = pos, ya + (yb - ya) * e
                if u >= 1.0:
                    planted[s], pyaw[s], last, swing = b, yb, s, None
            else:
                ankles[t, s], fyaw[t, s] = planted[s], pyaw[s]
    return ankles, fyaw


# --------------------------------------------------------------------------- realising


def _shoulders(body: Body, pelvis: np.ndarray, yaw: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    Rt = rotation_about_y(yaw) @ rotation_about_axis(np.array([1.0, 0, 0]), pitch)
    off = body.torso["left_shoulder"]
    return np.stack([pelvis + Rt @ (off * np.array([SIDE_SIGN[s], 1, 1])) for s in (LEFT, RIGHT)], 1)


def _free_wrists(body: Body, shoulders: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Relaxed hanging arms: (T, 2, 3)."""
    Ry = rotation_about_y(yaw)
    out = []
    for s in (LEFT, RIGHT):
        sh = shoulders[:, s]
        drop = np.minimum(0.93 * body.arm, sh[:, 1] - 0.15)
        w = sh + Ry @ np.array([SIDE_SIGN[s] * 0.05, 0.0, 0.08])
        w[:, 1] -= drop
        out.append(w)
    return np.stack(out, 1)


def _standing_feet(body: Body, root_xz: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    lock = np.ones(len(yaw), dtype=bool)
    return plan_feet(body, root_xz, yaw, lock)


def realise(body: Body, prog: Program) -> tuple[np.ndarray, np.ndarray]:
    """Joints (T, 52, 3) of a program and each wrist's distance from its grip (T, 2)."""
    T = len(prog.yaw)
    ankles, fyaw = plan_feet(body, prog.root_xz, prog.yaw, prog.feet_lock)
    pelvis_xz = prog.root_xz
    desired = body.standing_pelvis - prog.drop
    if prog.pelvis_override is not None:
        w = prog.override_weight[:, None]
        pelvis_xz = prog.root_xz * (1 - w) + prog.pelvis_override[:, [0, 2]] * w
        desired = desired * (1 - w[:, 0]) + prog.pelvis_override[:, 1] * w[:, 0]
    pel_y = rig.feasible_pelvis_height(body, pelvis_xz, prog.yaw, ankles, desired)
    pelvis = np.stack([pelvis_xz[:, 0], pel_y, pelvis_xz[:, 1]], -1)
    # Free hands hang from where the shoulders would be without the torso pitch: bending over an
    # object must not swing them into it.
    free = _free_wrists(body, _shoulders(body, pelvis, prog.yaw, np.zeros(T)), prog.yaw)
    # A hand approaches its grip in two stages: first to a pre-grip pose APPROACH metres off the
    # surface (and back along the fingers where the grip asks), with the grip's orientation (by w = 0.2)
    # and the fingers straight (w in [0, 0.6]), then in to the grip while the fingers close
    # (w in [0.6, 1]). Releasing runs it backwards.
    w_all = np.where([g is not None for g in prog.grips], prog.weight, 0.0)
    w1 = np.clip(w_all / 0.6, 0, 1)
    w2 = np.clip((w_all - 0.6) / 0.4, 0, 1)
    wf = np.clip(w_all / 0.2, 0, 1)
    wrists = free.copy()
    grip_frames = np.tile(np.eye(3), (T, 2, 1, 1))
    grip_curls = np.tile(rig.relaxed_curls(), (T, 2, 1))
    for s, g in enumerate(prog.grips):
        if g is None:
            continue
        grip_frames[:, s] = prog.obj_R @ g.frame
        gw = np.einsum("tij,j->ti", prog.obj_R, g.wrist) + prog.obj_t
        pre = gw + np.einsum("tij,j->ti", prog.obj_R, g.approach)
        early, late = np.clip(w1[:, s] / 0.6, 0, 1), np.clip((w1[:, s] - 0.4) / 0.6, 0, 1)
        wy, wxz = (early, late) if g.lead == "y" else (late, early)
        stage1 = np.stack([wxz, wy, wxz], -1)
        wrists[:, s] += (pre - free[:, s]) * stage1 + (gw - pre) * w2[:, s, None]
        grip_curls[:, s] = g.curls
    frames0 = np.tile(np.eye(3), (T, 2, 1, 1))
    relaxed = np.tile(rig.relaxed_curls(), (T, 2, 1))
    J0, _ = rig.pose(body, pelvis, prog.yaw, prog.pitch, ankles, fyaw, wrists, frames0, relaxed)
    frames = np.empty((T, 2, 3, 3))
    flat = rig.flat_curls()
    for s, (el, wr) in enumerate([(18, 20), (19, 21)]):
        free_f = rig.free_hand_frame(J0[:, el], J0[:, wr], prog.yaw, s)
        frames[:, s] = rig.slerp_frames(free_f, grip_frames[:, s], wf[:, s])
    curls = relaxed + (flat - relaxed) * wf[..., None]
    curls = curls + (grip_curls - curls) * w2[..., None]
    J, err = rig.pose(body, pelvis, prog.yaw, prog.pitch, ankles, fyaw, wrists, frames, curls)
    return J, err * (prog.weight > 0.999)


def grip_targets(grip: Grip, obj_R: np.ndarray, obj_t: np.ndarray) -> np.ndarray:
    """World wrist targets (2, 3) a grip needs reachable: the grip itself and its pre-grip pose."""
    wrist = obj_R @ grip.wrist + obj_t
    return np.stack([wrist, wrist + obj_R @ grip.approach])


_ARMS = (16, 17, 18, 19, 20, 21)
_LEGS = (1, 2, 4, 5, 7, 8, 10, 11)


def _pose_ok(body: Body, query: MeshQuery, root_xz, yaw, drops, pitches, obj_R, obj_t, grips: list,
             feet_xz=None, check_legs: bool = True, check_arms: bool = True,
             with_approach: bool = True) -> np.ndarray:
    """Which candidate postures (N,) reach every grip (and its pre-grip pose) while the body keeps
    BODY_CLEARANCE from the object.

    root_xz (2,), yaw scalar, drops/pitches (N,), object pose (3, 3), (3,); grips: per hand a
    :class:`Grip` or None; feet_xz: (2,) root position the feet stand under (default: the root)."""
    N = len(drops)
    rx = np.tile(root_xz, (N, 1))
    yw = np.full(N, float(yaw))
    fx = np.asarray(root_xz if feet_xz is None else feet_xz, float)[None]
    ankles, fyaw = _standing_feet(body, fx, yw[:1])
    ankles, fyaw = np.repeat(ankles, N, 0), np.repeat(fyaw, N, 0)
    pel_y = rig.feasible_pelvis_height(body, rx, yw, ankles, body.standing_pelvis - drops)
    pelvis = np.stack([rx[:, 0], pel_y, rx[:, 1]], -1)
    wrists = _free_wrists(body, _shoulders(body, pelvis, yw, np.zeros(N)), yw)
    targets = [None if g is None else grip_targets(g, obj_R, obj_t) for g in grips]
    for s, tg in enumerate(targets):
        if tg is not None:
            wrists[:, s] = tg[0]
    frames = np.tile(np.eye(3), (N, 2, 1, 1))
    curls = np.tile(rig.relaxed_curls(), (N, 2, 1))
    J, _ = rig.pose(body, pelvis, yw, pitches, ankles, fyaw, wrists, frames, curls)
    ok = np.ones(N, dtype=bool)
    for s, tg in enumerate(targets):
        if tg is not None:
            tg = tg if with_approach else tg[:1]
            reach = np.linalg.norm(J[:, 16 + s, None] - tg[None], axis=-1).max(1)
            ok &= reach < REACH_MARGIN * body.arm
    skip = set(() if check_legs else _LEGS) | set(() if check_arms else _ARMS)
    skip |= {20 + s for s, g in enumerate(grips) if g is not None}
    body_j = [j for j in range(22) if j not in skip]
    # a screening test at BODY_CLEARANCE from the surface: one sign ray is enough (realised
    # sequences are checked exactly)
    d = joint_object_distances(query, J[:, body_j], np.repeat(obj_R[None], N, 0), np.repeat(obj_t[None], N, 0),
                               robust_sign=False)
    return ok & (d.min(1) > BODY_CLEARANCE)


def _upright_ok(body: Body, query: MeshQuery, obj_R, obj_t, grips: list) -> bool:
    """Whether a person standing upright at the origin, facing +z, holds the grips (the hands are
    already on them: their approach poses need not be reachable)."""
    zero = np.zeros(1)
    return bool(_pose_ok(body, query, np.zeros(2), 0.0, zero, zero, obj_R, obj_t, grips,
                         with_approach=False)[0])


def solve_posture(body: Body, query: MeshQuery, root_xz, yaw, obj_R, obj_t, grips: list,
                  max_drop: float | None = None, min_drop: float = 0.0, max_pitch: float = 80.0,
                  **kw) -> tuple[float, float]:
    """Least crouch (pelvis drop metres, torso pitch radians up to ``max_pitch`` degrees) reaching
    the grips, such that the postures on the way to it (the same crouch scaled by 1/4, 1/2, 3/4)
    keep the legs and torso clear of the object too. Raises :class:`Infeasible`."""
    max_drop = 0.62 * body.standing_pelvis if max_drop is None else max_drop
    dd, pp = np.meshgrid(np.linspace(min_drop, max_drop, 12), np.radians(np.linspace(0, max_pitch, 9)),
                         indexing="ij")
    dd, pp = dd.ravel(), pp.ravel()
    root_xz = np.asarray(root_xz, float)
    ok = _pose_ok(body, query, root_xz, yaw, dd, pp, obj_R, obj_t, grips, **kw)
    cost = dd / max(max_drop, 1e-6) + pp / np.radians(80)
    fracs = np.array([0.25, 0.5, 0.75])
    for i in np.argsort(np.where(ok, cost, np.inf), kind="stable")[: int(ok.sum())]:
        way = _pose_ok(body, query, root_xz, yaw, min_drop + (dd[i] - min_drop) * fracs, pp[i] * fracs,
                       obj_R, obj_t, [None, None], check_arms=False, **kw)
        if way.all():
            return float(dd[i]), float(pp[i])
    raise Infeasible("no posture reaches the grips")


def _grip_weight(T: int, reach: tuple[int, int], release: tuple[int, int]) -> np.ndarray:
    """Grip weight (T,): 0 -> 1 over the reach phase (starting a little late, so the crouch leads
    the hand), 1 -> 0 over the release phase."""
    (a, b), (c, d) = reach, release
    return keys(T, [(a + (b - a) // 6, 0.0), (b, 1.0), (c, 1.0), (d - (d - c) // 6, 0.0)])


def _mid(phase: tuple[int, int]) -> int:
    return (phase[0] + phase[1]) // 2


# --------------------------------------------------------------------------- grips


def _grip(wrist, frame, curls, approach, obj_R, obj_t, lead: str = "y") -> Grip:
    """A grip given in world coordinates, stored in the object frame."""
    return Grip(obj_R.T @ (wrist - obj_t), obj_R.T @ frame, curls, obj_R.T @ approach, lead)


def flat_grip(body: Body, centre: np.ndarray, normal: np.ndarray, finger_dir: np.ndarray,
              obj_R: np.ndarray, obj_t: np.ndarray, retreat: float = 0.0) -> tuple[Grip, np.ndarray]:
    """Palm flat on a face: hand centre at ``centre`` (world), face outward ``normal``, fingers along
    ``finger_dir``. The hand comes in along the normal, and from ``retreat`` hand lengths back
    along its fingers (to slide under an overhang). Returns the grip and the world wrist target."""
    frame = rig.frame_from(np.asarray(finger_dir, float), -np.asarray(normal, float))
    wrist = centre - SKIN * frame[:, 1] - 0.5 * body.hand_length * frame[:, 0]
    approach = -APPROACH * frame[:, 1] - retreat * body.hand_length * frame[:, 0]
    # sliding in under an overhang: get beside it first, then to its height
    lead = "xz" if retreat > 0 else "y"
    return _grip(wrist, frame, rig.flat_curls(), approach, obj_R, obj_t, lead), wrist


def wrap_grip(body: Body, side: int, axis_point: np.ndarray, axis: np.ndarray, radius: float,
              towards_palm: np.ndarray, obj_R: np.ndarray, obj_t: np.ndarray) -> tuple[Grip, np.ndarray]:
    """Fingers closed around a cylinder (world axis point, unit axis, radius), palm on the side
    ``towards_palm`` (unit, perpendicular to the axis), thumb along +axis."""
    curls, back = rig.wrap_curls(body, radius)
    u = towards_palm - np.dot(towards_palm, axis) * axis
    u /= np.linalg.norm(u)
    n = -u
    f = np.cross(n, axis) if side == RIGHT else np.cross(axis, n)
    frame = np.stack([f, n, np.cross(f, n)], -1)
    wrist = axis_point + u * (radius + SKIN) - back * f
    return _grip(wrist, frame, curls, -APPROACH * n, obj_R, obj_t), wrist


# --------------------------------------------------------------------------- interactions


def _ground_pose(x: float, z: float, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    return rotation_about_y(np.array(yaw)), np.array([x, 0.0, z])


def _carry_phases(rng, tl: Timeline):
    tl.add("stand", rng.uniform(0.4, 0.9)).add("reach", rng.uniform(0.8, 1.2)).add("lift", rng.uniform(0.8, 1.2))
    distance, turn = rng.uniform(0.8, 2.6), np.radians(rng.uniform(-60, 60))
    tl.add("walk", distance / rng.uniform(0.6, 0.95) + 0.4)
    tl.add("down", rng.uniform(0.8, 1.2)).add("release", rng.uniform(0.6, 0.9)).add("end", rng.uniform(0.3, 0.8))
    return distance, turn


def _carry_program(body, query, inst, rng, grips_at, ground_yaw, dz_options, carry_options, action):
    """Shared by lift_carry and carry_furniture: reach an object on the ground with both hands,
    lift it to a carry pose, walk, put it down, let go."""
    tl = Timeline()
    distance, turn = _carry_phases(rng, tl)
    T = tl.t
    root0 = np.zeros(2)
    for dz in dz_options:
        R0, t0 = _ground_pose(0.0, dz, ground_yaw)
        try:
            grips, wrists = grips_at(R0, t0)
            drop, pitch = solve_posture(body, query, root0, 0.0, R0, t0, grips)
            break
        except Infeasible:
            continue
    else:
        raise Infeasible("object out of reach")
    R_off = R0
    for up, fwd in carry_options:
        t_off = np.array([0.0, up, fwd])
        if _upright_ok(body, query, R_off, t_off, grips):
            break
    else:
        raise Infeasible("no carry pose")
    a_walk, b_walk = tl.at("walk")
    root_xz, yaw = walk_path(T, a_walk, b_walk, distance, turn)
    Rc, tc = root_pose(root_xz, yaw, R_off, t_off)
    b = b_walk
    Ry_end = rotation_about_y(np.array(yaw[b]))
    Rg = Ry_end @ R0
    for dz in dz_options:
        tg = np.array([root_xz[b, 0], 0.0, root_xz[b, 1]]) + Ry_end @ np.array([0.0, 0.0, dz])
        try:
            drop2, pitch2 = solve_posture(body, query, root_xz[b], yaw[b], Rg, tg, grips)
            break
        except Infeasible:
            continue
    else:
        raise Infeasible("nowhere to put the object down")
    lift_w = keys(T, [(tl.at("lift")[0], 0.0), (tl.at("lift")[1], 1.0)])
    down_w = keys(T, [(tl.at("down")[0], 0.0), (tl.at("down")[1], 1.0)])
    obj_R, obj_t = blend_pose(np.repeat(R0[None], T, 0), np.repeat(t0[None], T, 0), Rc, tc, lift_w, "first")
    obj_R, obj_t = blend_pose(obj_R, obj_t, np.repeat(Rg[None], T, 0), np.repeat(tg[None], T, 0), down_w, "last")
    s_reach, e_reach = tl.at("reach")
    s_down, e_down = tl.at("down")
    s_rel, e_rel = tl.at("release")
    m_reach, m_rel = _mid(tl.at("reach")), _mid(tl.at("release"))
    drop_t = keys(T, [(s_reach, 0.0), (m_reach, drop), (e_reach, drop), (tl.at("lift")[1], 0.0), (s_down, 0.0),
                      (e_down, drop2), (m_rel, drop2), (e_rel, 0.0)])
    pitch_t = keys(T, [(s_reach, 0.0), (m_reach, pitch), (e_reach, pitch), (tl.at("lift")[1], 0.0), (s_down, 0.0),
                       (e_down, pitch2), (m_rel, pitch2), (e_rel, 0.0)])
    w = _grip_weight(T, tl.at("reach"), tl.at("release"))
    lock = np.ones(T, dtype=bool)
    lock[a_walk: e_down] = False
    lock[s_down:] = True
    return Program(root_xz, yaw, drop_t, pitch_t, obj_R, obj_t, np.stack([w, w], 1), grips, lock,
                   details={"distance": distance, "turn_deg": float(np.degrees(turn))})


def lift_carry(body: Body, inst: ShapeInstance, query: MeshQuery, rng) -> Program:
    hx, hy, hz = inst.affordance["half"]
    height_frac = rng.uniform(0.35, 0.65)

    def grips_at(R, t):
        grips, wrists = [], []
        for side in (LEFT, RIGHT):
            normal = R @ np.array([SIDE_SIGN[side], 0.0, 0.0])
            centre = t + R @ np.array([SIDE_SIGN[side] * hx, 2 * hy * height_frac, 0.0])
            g, w = flat_grip(body, centre, normal, R @ np.array([0.0, 0.0, 1.0]), R, t)
            grips.append(g)
            wrists.append(w)
        return grips, wrists

    dz = [hz + d for d in (0.22, 0.28, 0.34, 0.42, 0.50, 0.58)]
    H = body.height
    carry = [(h * H - hy, hz + f) for h in (0.55, 0.5, 0.6) for f in (0.08, 0.14, 0.2)]
    return _carry_program(body, query, inst, rng, grips_at, 0.0, dz, carry, "lift_carry")


def carry_furniture(body: Body, inst: ShapeInstance, query: MeshQuery, rng) -> Program:
    sx, sy, sz = inst.affordance["seat_half"]
    bottom = inst.affordance["seat_top"] - 2 * sy
    round_seat = inst.params.get("round_seat", False)
    inner = (0.68 * sx) if round_seat else (sx - 0.06)

    def grips_at(R, t):
        grips, wrists = [], []
        for side in (LEFT, RIGHT):
            # object frame: the chair faces the person (rotated by pi), so the person's left is -x
            x_obj = -SIDE_SIGN[side] * inner
            # a little towards the front (nearer the person), clear of the legs
            centre = t + R @ np.array([x_obj, bottom, 0.0 if round_seat else 0.15 * sz])
            finger = R @ np.array([np.sign(-x_obj), 0.0, 0.0])
            g, w = flat_grip(body, centre, R @ np.array([0.0, -1.0, 0.0]), finger, R, t, retreat=RETREAT)
            grips.append(g)
            wrists.append(w)
        return grips, wrists

    dz = [sz + d for d in (0.18, 0.24, 0.30, 0.38, 0.46)]
    H = body.height
    carry = [(h * H - bottom, sz + f) for h in (0.56, 0.6, 0.64, 0.68) for f in (0.03, 0.07, 0.12)]
    return _carry_program(body, query, inst, rng, grips_at, np.pi, dz, carry, "carry_furniture")


def push(body: Body, inst: ShapeInstance, query: MeshQuery, rng) -> Program:
    tl = Timeline()
    tl.add("stand", rng.uniform(0.4, 0.9)).add("reach", rng.uniform(0.8, 1.2))
    distance, turn = rng.uniform(0.6, 2.0), np.radians(rng.uniform(-30, 30))
    tl.add("push", distance / rng.uniform(0.4, 0.7) + 0.4).add("release", rng.uniform(0.6, 0.9)).add("end", rng.uniform(0.4, 0.9))
    T = tl.t
    if inst.category == "table":
        hx, _, hz = inst.affordance["top_half"]
        top = inst.affordance["top"]
    else:
        hx, hy, hz = inst.affordance["half"]
        top = 2 * hy
    on_top = inst.category == "table" or top < 0.36 or rng.uniform() < 0.3
    if on_top:  # palms down on the top, near the edge in front of the person
        spread = min(0.2, hx - 0.08)

        def grips_at(R, t):
            out = [flat_grip(body, t + R @ np.array([SIDE_SIGN[s] * spread, top, -hz + 0.1]),
                             R @ np.array([0, 1.0, 0]), R @ np.array([0, 0, 1.0]), R, t) for s in (LEFT, RIGHT)]
            return [o[0] for o in out], [o[1] for o in out]
    else:  # palms on the face in front of the person, fingers up
        spread = min(0.16, hx - 0.07)

        def grips_at(R, t):
            out = [flat_grip(body, t + R @ np.array([SIDE_SIGN[s] * spread, top - 0.11, -hz]),
                             R @ np.array([0, 0, -1.0]), R @ np.array([0, 1.0, 0]), R, t) for s in (LEFT, RIGHT)]
            return [o[0] for o in out], [o[1] for o in out]
    for d in (0.25, 0.32, 0.40, 0.48):
        R0, t0 = _ground_pose(0.0, hz + d, 0.0)
        try:
            grips, wrists = grips_at(R0, t0)
            drop, pitch = solve_posture(body, query, np.zeros(2), 0.0, R0, t0, grips,
                                        max_drop=0.45 * body.standing_pelvis)
            break
        except Infeasible:
            continue
    else:
        raise Infeasible("object out of reach")
    a, b = tl.at("push")
    root_xz, yaw = walk_path(T, a, b, distance, turn)
    obj_R, obj_t = root_pose(root_xz, yaw, R0, t0)
    s_reach, e_reach = tl.at("reach")
    s_rel, e_rel = tl.at("release")
    m_reach, m_rel = _mid(tl.at("reach")), _mid(tl.at("release"))
    drop_t = keys(T, [(s_reach, 0.0), (m_reach, drop), (m_rel, drop), (e_rel, 0.0)])
    pitch_t = keys(T, [(s_reach, 0.0), (m_reach, pitch), (m_rel, pitch), (e_rel, 0.0)])
    w = _grip_weight(T, tl.at("reach"), tl.at("release"))
    lock = np.ones(T, dtype=bool)
    lock[a:b + 15] = False
    return Program(root_xz, yaw, drop_t, pitch_t, obj_R, obj_t, np.stack([w, w], 1), grips, lock,
                   details={"distance": distance, "turn_deg": float(np.degrees(turn))})


def sit(body: Body, inst: ShapeInstance, query: MeshQuery, rng) -> Program:
    tl = Timeline()
    tl.add("stand", rng.uniform(0.5, 1.0)).add("down", rng.uniform(1.0, 1.5)).add("seated", rng.uniform(1.2, 3.0))
    tl.add("up", rng.uniform(1.0, 1.5)).add("release", rng.uniform(0.4, 0.7)).add("end", rng.uniform(0.4, 0.8))
    T = tl.t
    sx, sy, sz = inst.affordance["seat_half"]
    top = inst.affordance["seat_top"]
    round_seat = inst.params.get("round_seat", False)
    inner = 0.7 * sx if round_seat else sx - 0.05
    H = body.height
    stand_z = inst.affordance["front_z"] + rng.uniform(0.12, 0.2)
    # chair at the origin facing +z; the person stands in front of it, facing away (+z)
    R0, t0 = _ground_pose(0.0, 0.0, 0.0)
    root_xz = np.tile([0.0, stand_z], (T, 1))
    yaw = np.zeros(T)
    seat_z = rng.uniform(0.0, 0.06)
    seated = np.array([0.0, top + 0.07 * H, seat_z])
    s_down, e_down = tl.at("down")
    s_up, e_up = tl.at("up")
    ow = keys(T, [(s_down, 0.0), (e_down, 1.0), (s_up, 1.0), (e_up, 0.0)])
    over = np.tile(seated, (T, 1))
    lean = np.radians(rng.uniform(20, 35))
    grips, wrists = [], []
    hz = inst.affordance["front_z"] - rng.uniform(0.03, 0.06)  # hands near the front edge
    inner = 0.6 * sx if round_seat else sx - 0.05
    for s in (LEFT, RIGHT):
        centre = np.array([SIDE_SIGN[s] * inner, top, hz])
        g, wr = flat_grip(body, centre, np.array([0, 1.0, 0]), np.array([0, 0, 1.0]), R0, t0)
        grips.append(g)
        wrists.append(wr)
    drop = body.standing_pelvis - seated[1]
    _, rest_pitch = solve_posture(body, query, seated[[0, 2]], 0.0, R0, t0, grips, max_drop=drop,
                                  min_drop=drop, feet_xz=np.array([0.0, stand_z]), check_legs=False,
                                  max_pitch=50.0)
    pitch = keys(T, [(s_down, 0.0), ((s_down + e_down) // 2, max(lean, rest_pitch)), (e_down, rest_pitch),
                     (s_up, rest_pitch), ((s_up + e_up) // 2, max(lean, rest_pitch)), (e_up, 0.0)])
    s_rel, e_rel = tl.at("release")
    w = keys(T, [((s_down + e_down) // 2, 0.0), (e_down, 1.0), (s_up, 1.0), (s_up + (e_up - s_up) // 2, 0.0)])
    return Program(root_xz, yaw, np.zeros(T), pitch, np.repeat(R0[None], T, 0), np.repeat(t0[None], T, 0),
                   np.stack([w, w], 1), grips, np.ones(T, dtype=bool), over, ow)


def _handheld(body: Body, inst: ShapeInstance, query: MeshQuery, rng, action: str) -> Program:
    """Pick a bottle or mug up from the floor with one hand, drink or pour, put it back."""
    tl = Timeline()
    tl.add("stand", rng.uniform(0.4, 0.8)).add("reach", rng.uniform(0.9, 1.3)).add("lift", rng.uniform(0.8, 1.2))
    tl.add("act_in", rng.uniform(0.6, 1.0)).add("act", rng.uniform(0.8, 1.8)).add("act_out", rng.uniform(0.6, 1.0))
    tl.add("down", rng.uniform(0.9, 1.3)).add("release", rng.uniform(0.5, 0.8)).add("end", rng.uniform(0.3, 0.7))
    T = tl.t
    side = RIGHT if rng.uniform() < 0.75 else LEFT
    aff = inst.affordance
    r, grip_y = aff["radius"], aff["grip_y"]
    axis = np.array([0.0, 1.0, 0.0])
    H = body.height
    x = SIDE_SIGN[side] * rng.uniform(0.12, 0.24)
    for dz in (0.30, 0.38, 0.46, 0.55):
        towards = np.array([SIDE_SIGN[side] * 0.4, 0.0, -1.0])  # palm faces the object from behind
        # the fingers wrap towards f; a mug's handle (+x of its mesh) goes opposite to them
        n = -towards / np.linalg.norm(towards)
        f = np.cross(n, axis) if side == RIGHT else np.cross(axis, n)
        yaw0 = np.arctan2(-(-f)[2], (-f)[0]) if inst.category == "mug" else rng.uniform(-np.pi, np.pi)
        R0, t0 = _ground_pose(x, dz, yaw0)
        g, wr = wrap_grip(body, side, t0 + np.array([0, grip_y, 0]), axis, r, towards, R0, t0)
        hand_grips = [None, None]
        hand_grips[side] = g
        try:
            drop, pitch = solve_posture(body, query, np.zeros(2), 0.0, R0, t0, hand_grips)
            break
        except Infeasible:
            continue
    else:
        raise Infeasible("object out of reach")
    grips = [None, None]
    grips[side] = g
    # held poses in the root frame (the root does not move in this interaction)
    grip_obj = np.array([0.0, grip_y, 0.0])
    R_chest = R0
    t_chest = np.array([SIDE_SIGN[side] * 0.12, 0.62 * H, 0.28]) - R0 @ grip_obj
    if action == "drink":
        lips = np.array([0.0, body.standing_pelvis + body.torso["head"][1] - 0.03, body.torso["head"][2] + 0.10])
        R_act = rotation_about_axis(np.array([1.0, 0, 0]), -np.radians(rng.uniform(100, 125))) @ R0
        t_act = lips - R_act @ np.array([0.0, aff["mouth_y"], 0.0])
    else:
        R_act = rotation_about_axis(np.array([0, 0, 1.0]), -SIDE_SIGN[side] * np.radians(rng.uniform(80, 110))) @ R0
        t_act = R_chest @ grip_obj + t_chest + np.array([0, 0.04, 0.04]) - R_act @ grip_obj
    root_xz, yaw = np.zeros((T, 2)), np.zeros(T)
    for R_try, t_try in ((R_chest, t_chest), (R_act, t_act)):
        if not _upright_ok(body, query, R_try, t_try, grips):
            raise Infeasible(f"{action} pose out of reach")
    hold_keys = [(tl.at("lift")[1], 0.0), (tl.at("act_in")[1], 1.0), (tl.at("act")[1], 1.0), (tl.at("act_out")[1], 0.0)]
    act_w = keys(T, hold_keys)
    Rh, th = blend_pose(np.repeat(R_chest[None], T, 0), np.repeat(t_chest[None], T, 0),
                        np.repeat(R_act[None], T, 0), np.repeat(t_act[None], T, 0), act_w)
    lift_w = keys(T, [(tl.at("lift")[0], 0.0), (tl.at("lift")[1], 1.0)])
    down_w = keys(T, [(tl.at("down")[0], 0.0), (tl.at("down")[1], 1.0)])
    ground_R, ground_t = np.repeat(R0[None], T, 0), np.repeat(t0[None], T, 0)
    obj_R, obj_t = blend_pose(ground_R, ground_t, Rh, th, lift_w, "first")
    obj_R, obj_t = blend_pose(obj_R, obj_t, ground_R, ground_t, down_w, "last")
    s_reach, e_reach = tl.at("reach")
    s_down, e_down = tl.at("down")
    s_rel, e_rel = tl.at("release")
    m_reach, m_rel = _mid(tl.at("reach")), _mid(tl.at("release"))
    drop_t = keys(T, [(s_reach, 0.0), (m_reach, drop), (e_reach, drop), (tl.at("lift")[1], 0.0), (s_down, 0.0), (e_down, drop),
                      (m_rel, drop), (e_rel, 0.0)])
    pitch_t = keys(T, [(s_reach, 0.0), (m_reach, pitch), (e_reach, pitch), (tl.at("lift")[1], 0.0), (s_down, 0.0), (e_down, pitch),
                       (m_rel, pitch), (e_rel, 0.0)])
    w1 = _grip_weight(T, tl.at("reach"), tl.at("release"))
    w = np.zeros((T, 2))
    w[:, side] = w1
    return Program(root_xz, yaw, drop_t, pitch_t, obj_R, obj_t, w, grips, np.ones(T, dtype=bool),
                   details={"hand": "right" if side == RIGHT else "left"})


def drink(body, inst, query, rng) -> Program:
    return _handheld(body, inst, query, rng, "drink")


def pour(body, inst, query, rng) -> Program:
    return _handheld(body, inst, query, rng, "pour")


PROGRAMS = {"lift_carry": lift_carry, "push": push, "sit": sit, "drink": drink, "pour": pour,
            "carry_furniture": carry_furniture}


# --------------------------------------------------------------------------- checks and entry point


def check(seq_joints, obj_R, obj_t, vertices, dist, weight, wrist_err) -> str | None:
    """Why a realised draw is not acceptable, or None."""
    bl = bone_lengths(seq_joints)
    if np.abs(bl - bl[:1]).max() > 1e-3:
        return "bone lengths vary"
    if dist.min() < -MAX_PENETRATION:
        return f"penetration {-dist.min():.3f} m"
    if wrist_err.max() > 2e-3:
        return "hand off its grip"
    low = lowest_point(vertices, obj_R, obj_t)
    if low.min() < -1e-3:
        return "object below ground"
    held = (dist[:, HAND_JOINTS] < 0.03).any(1)
    if ((low > 0.005) & ~held).any():
        return "object floating"
    if (seq_joints[..., 1] < -1e-3).any():
        return "joint below ground"
    return None


def generate_sequence(action: str, inst: ShapeInstance, query: MeshQuery, rng: np.random.Generator,
                      max_tries: int = 25) -> SyntheticSequence:
    """One checked sequence of ``action`` with ``inst``. Redraws the person and the interaction's
    parameters until a draw passes :func:`check`; raises :class:`Infeasible` after ``max_tries``."""
    if inst.category not in ACTIONS[action]:
        raise ValueError(f"action {action!r} does not apply to category {inst.category!r}")
    last = ""
    for _ in range(max_tries):
        body = rig.make_body(rng.uniform(1.5, 1.9), rng)
        try:
            prog = PROGRAMS[action](body, inst, query, rng)
        except Infeasible as exc:
            last = str(exc)
            continue
        J, err = realise(body, prog)
        dist = joint_object_distances(query, J, prog.obj_R, prog.obj_t)
        why = check(J, prog.obj_R, prog.obj_t, inst.vertices, dist, prog.weight, err)
        if why is not None:
            last = why
            continue
        # a random placement in the world: yaw about y and a shift on the ground
        Rw = rotation_about_y(np.array(rng.uniform(-np.pi, np.pi)))
        tw = np.array([rng.uniform(-2, 2), 0.0, rng.uniform(-2, 2)])
        J = J @ Rw.T + tw
        obj_R = Rw @ prog.obj_R
        obj_t = prog.obj_t @ Rw.T + tw
        texts = captions(action, inst.category, rng, distance=prog.details.get("distance", 0.0),
                         turn_deg=prog.details.get("turn_deg", 0.0), hand=prog.details.get("hand", "right"))
        return SyntheticSequence(
            action=action, texts=texts, height=body.height, joints=J,
            hand_rot=rig.hand_rotation_scalars(J), obj_R=obj_R, obj_t=obj_t,
            contacts=contact_labels(dist), foot_contacts=foot_contacts(J, FPS),
            penetration=float(max(0.0, -dist.min())),
        )
    raise Infeasible(f"{action} with {inst.name}: no valid draw in {max_tries} tries (last: {last})")
