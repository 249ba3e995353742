"""Physical metrics of HOI motions (FACTS §2, the paper's appendix "Evaluation Metrics"), on the
real frames of each sequence only, for any dataset of our schema.

Per sequence: foot-skating ratio (``skating``: "paper" or "public"), penetration
(``penetration``: "paper" = object vertices against the body, "public" = joints against the object),
contact ratio (joints within 0.05 m of the object surface); against a reference motion (the ground
truth a sample was generated for): frame-wise contact precision / recall / F1 over all joints
(C_*) and hands only (CH_*). A dataset's value is the mean over its sequences.

Shapes: T frames, 52 joints, V object vertices.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from pipeline import metrics
from pipeline.contacts import MeshQuery, joint_object_distances

EVAL_CONTACT = metrics.HOLD_DISTANCE  # FACTS §2: contact threshold for evaluation (0.05 m)
PUBLIC_PENETRATION_DROP = 4  # the public code leaves out the last 4 frames


@dataclass(frozen=True)
class PhysicalConfig:
    skating: str = "paper"  # "paper" (GMD: foot joints below 0.05 m, > 0.025 m/frame) | "public"
    penetration: str = "paper"  # "paper" (object vertices vs the body proxy) | "public" (joints vs object)
    contact_threshold: float = EVAL_CONTACT

    def __post_init__(self):
        for name in ("skating", "penetration"):
            if getattr(self, name) not in ("paper", "public"):
                raise ValueError(f"{name}: must be 'paper' or 'public', got {getattr(self, name)!r}")
        if not self.contact_threshold > 0:
            raise ValueError(f"contact_threshold: must be > 0, got {self.contact_threshold!r}")

    def to_dict(self) -> dict:
        return asdict(self)


def real_frames(frame_mask: np.ndarray | None, T: int) -> np.ndarray:
    """Indices of the real frames: ``frame_mask`` (T,) bool, or all T when None. A mask must mark
    a prefix (padding sits at the end, as in our windows)."""
    if frame_mask is None:
        return np.arange(T)
    m = np.asarray(frame_mask, bool)
    if m.shape != (T,):
        raise ValueError(f"frame_mask: expected shape ({T},), got {m.shape}")
    n = int(m.sum())
    if not m[:n].all():
        raise ValueError("frame_mask: real frames must come first (padding at the end)")
    return np.arange(n)


def sequence_physical(joints: np.ndarray, obj_R: np.ndarray, obj_t: np.ndarray, query: MeshQuery,
                      vertices: np.ndarray, fps: float, config: PhysicalConfig = PhysicalConfig(),
                      frame_mask: np.ndarray | None = None) -> tuple[dict[str, float], np.ndarray]:
    """The per-sequence metrics ``{"fsr", "penetration", "contact", "jitter", "bones", "speed"}`` and
    the (T', 52) signed joint–object distances they were measured on (T' real frames), for contact
    matching. ``jitter``: the mean |second difference| of the joints in mm per frame²
    (:func:`second_difference`); ``bones``: the bone-length spread in mm (:func:`bone_length_spread`);
    ``speed``: the joints' mean speed in m/s (:func:`mean_speed`; a motion too still to skate or
    jitter shows here).

    joints (T, 52, 3) world; obj_R (T, 3, 3), obj_t (T, 3) the object's pose; ``query`` /
    ``vertices`` (V, 3) the object's mesh in its own frame; ``frame_mask`` (T,) the real frames
    (padded frames are cut before anything is measured)."""
    J = np.asarray(joints, np.float64)
    if J.ndim != 3 or J.shape[1:] != (52, 3):
        raise ValueError(f"joints: expected shape (T, 52, 3), got {J.shape}")
    T = len(J)
    R, t = np.asarray(obj_R, np.float64), np.asarray(obj_t, np.float64)
    if R.shape != (T, 3, 3) or t.shape != (T, 3):
        raise ValueError(f"obj_R, obj_t: expected shapes ({T}, 3, 3), ({T}, 3), got {R.shape}, {t.shape}")
    keep = real_frames(frame_mask, T)
    J, R, t = J[keep], R[keep], t[keep]
    dist = joint_object_distances(query, J, R, t).astype(np.float64) if len(J) else np.zeros((0, 52))
    if config.skating == "paper":
        fsr = metrics.foot_skating(J)
    else:
        fsr = metrics.foot_skating_public(J, fps)
    if config.penetration == "paper":
        pen = metrics.penetration_body(vertices, R, t, J)
    else:
        pen = metrics.penetration_joints(dist, drop_last=PUBLIC_PENETRATION_DROP)
    contact = metrics.contact_ratio(dist, config.contact_threshold) if dist.size else 0.0
    return {"fsr": fsr, "penetration": pen, "contact": contact, "jitter": 1000 * second_difference(J),
            "bones": 1000 * bone_length_spread(J) if len(J) else 0.0, "speed": mean_speed(J, fps)}, dist


def contact_matching(reference_distances: np.ndarray, distances: np.ndarray,
                     threshold: float = EVAL_CONTACT) -> dict[str, float]:
    """C_prec, C_rec, C_F1 (all 52 joints) and CH_prec, CH_rec, CH_F1 (hands: the minimum over the
    30 finger joints per frame) of a motion against its reference, over the frames both have.
    Both (T, 52) signed joint–object distances, each to its own object."""
    ref, res = np.asarray(reference_distances, float), np.asarray(distances, float)
    for name, a in (("reference_distances", ref), ("distances", res)):
        if a.ndim != 2 or a.shape[1] != 52:
            raise ValueError(f"{name}: expected shape (T, 52), got {a.shape}")
    n = min(len(ref), len(res))
    ref, res = ref[:n], res[:n]
    c = metrics.contact_prf(ref, res, threshold)
    h = metrics.contact_prf(ref, res, threshold, hands_only=True)
    return {"c_prec": c[0], "c_rec": c[1], "c_f1": c[2], "ch_prec": h[0], "ch_rec": h[1], "ch_f1": h[2]}


def second_difference(joints: np.ndarray) -> float:
    """Jitter as the mean |second difference| of the joint coordinates (metres per frame²) of
    joints (T, J, 3); 0 for T < 3. Compared as a ratio to the ground truth's on the same rows."""
    j = np.asarray(joints, float)
    if j.ndim != 3 or j.shape[-1] != 3:
        raise ValueError(f"joints: expected shape (T, J, 3), got {j.shape}")
    return float(np.abs(np.diff(j, n=2, axis=0)).mean()) if len(j) >= 3 else 0.0


def mean_speed(joints: np.ndarray, fps: float) -> float:
    """The joints' mean speed, |p_{t+1} - p_t| * fps averaged over the frame steps and joints
    (m/s), of joints (T, J, 3); 0 for T < 2. Compared to the ground truth's on the same rows."""
    j = np.asarray(joints, float)
    if j.ndim != 3 or j.shape[-1] != 3:
        raise ValueError(f"joints: expected shape (T, J, 3), got {j.shape}")
    return float(np.linalg.norm(np.diff(j, axis=0), axis=-1).mean() * fps) if len(j) >= 2 else 0.0


def bone_length_spread(joints: np.ndarray) -> float:
    """How much the bones' lengths vary over a motion: each bone's standard deviation over the
    frames, the mean over the 51 bones (metres). joints (T, 52, 3); 0 for a captured skeleton."""
    from pipeline.skeleton import bone_lengths

    return float(bone_lengths(np.asarray(joints, float)).std(0).mean())
