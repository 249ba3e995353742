"""Measuring correspondence against the parametric ground truth of the embedded objects, with
two baselines: nearest points without canonicalisation, and PCA-axis alignment."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .clouds import ObjectCloud, random_rotations
from .dense import correspond
from .frames import rotation_angle, symmetry_group
from .model import Canonicaliser, canonical_rotation

METHODS = ("network", "network_no_refine", "pca_signed_refine", "nearest", "pca")
BASELINES = ("nearest", "pca")


def ground_truth(src: ObjectCloud, tgt: ObjectCloud) -> np.ndarray:
    """For each source sample, the target sample on the same part with the nearest parametric
    coordinate: (P,) indices into the target's samples."""
    if src.params is None or tgt.params is None:
        raise ValueError("ground truth needs parametric coordinates (embedded objects only)")
    out = np.empty(len(src.points), dtype=np.int64)
    for part in np.unique(src.params[:, 0]):
        s = np.where(src.params[:, 0] == part)[0]
        t = np.where(tgt.params[:, 0] == part)[0]
        if len(t) == 0:
            raise ValueError(f"part {int(part)} of {src.name} has no counterpart on {tgt.name}")
        _, j = cKDTree(tgt.params[t, 1:]).query(src.params[s, 1:])
        out[s] = t[j]
    return out


def pair_error(pred: np.ndarray, gt: np.ndarray, symmetries: np.ndarray) -> float:
    """Mean distance (normalised units) of predicted to true target points, both (P, 3) in the
    target's normalised mesh frame, the best over the target's symmetries (K, 3, 3)."""
    return float(min(np.linalg.norm(pred - gt @ S.T, axis=1).mean() for S in symmetries))


def naive_pca_frame(points: np.ndarray) -> np.ndarray:
    """Baseline (b): principal axes by decreasing variance with the signs the eigen-solver returns,
    made right-handed (no disambiguation of the signs)."""
    c = points - points.mean(0)
    _, v = np.linalg.eigh(c.T @ c)
    F = v[:, ::-1].T.copy()
    if np.linalg.det(F) < 0:
        F[2] = -F[2]
    return F


def predict(method: str, model: Canonicaliser | None, src: ObjectCloud, tgt: ObjectCloud) -> np.ndarray:
    """Predicted target indices (P,) for the source samples.

    network: the full method (canonicaliser, then refinement); network_no_refine: nearest points
    in the network's canonical frame; pca_signed_refine: the refinement after the sign-fixed PCA
    frame, without the network (an ablation); nearest: baseline (a); pca: baseline (b)."""
    if method == "nearest":
        return cKDTree(tgt.points).query(src.points)[1]
    if method == "pca":
        ys = (src.points - src.points.mean(0)) @ naive_pca_frame(src.points).T
        yt = (tgt.points - tgt.points.mean(0)) @ naive_pca_frame(tgt.points).T
        return cKDTree(yt).query(ys)[1]
    net = None if method == "pca_signed_refine" else model
    return correspond(net, src.points, src.normals, tgt.points, tgt.normals,
                      refine=method != "network_no_refine").target_index


@dataclass
class CategoryReport:
    category: str
    pairs: int
    errors: dict[str, list[float]]  # method -> per-pair mean error
    canonical_angles_deg: list[float]  # per held-out rotated instance
    seconds_per_pair: float

    def mean(self, method: str) -> float:
        return float(np.mean(self.errors[method]))


def canonical_angles(model: Canonicaliser, train: list[ObjectCloud], test: list[ObjectCloud],
                     rng: np.random.Generator, rotations: int = 4) -> list[float]:
    """Angle (degrees) between each rotated held-out instance's predicted canonical frame and the
    category's canonical frame, modulo the instance's symmetries.

    For an input turned by R, the network's canonical rotation C should satisfy C R = G for one G
    per category; G is the chordal mean of C R over rotated training instances."""
    def m_of(c: ObjectCloud, R: np.ndarray) -> np.ndarray:
        r = c.rotated(R)
        return canonical_rotation(model, r.points, r.normals) @ R

    ms = [m_of(c, R) for c in train for R in random_rotations(rng, rotations)]
    # align each to the first modulo symmetry before averaging
    ref = ms[0]
    sym0 = symmetry_group(train[0].category, train[0].shape_params)
    aligned = [min((m @ S for S in sym0), key=lambda x: rotation_angle(ref.T @ x)) for m in ms]
    u, _, vt = np.linalg.svd(np.sum(aligned, 0))
    G = u @ np.diag([1, 1, np.sign(np.linalg.det(u @ vt))]) @ vt
    out = []
    for c in test:
        sym = symmetry_group(c.category, c.shape_params)
        for R in random_rotations(rng, rotations):
            m = m_of(c, R)
            out.append(float(np.degrees(min(rotation_angle(G.T @ m @ S) for S in sym))))
    return out


def evaluate_category(model: Canonicaliser, train: list[ObjectCloud], test: list[ObjectCloud],
                      seed: int = 0, max_pairs: int = 24) -> CategoryReport:
    """Correspondence error of every method on randomly rotated (source, target) pairs whose target
    is held out from training (sources: held-out and training instances)."""
    import time

    rng = np.random.default_rng(seed)
    pairs = [(s, t) for t in test for s in test + train if s.object_id != t.object_id][:max_pairs]
    errors = {m: [] for m in METHODS}
    t_net = 0.0
    for s, t in pairs:
        Rs, Rt = random_rotations(rng, 2)
        rs, rt = s.rotated(Rs), t.rotated(Rt)
        gt = t.points[ground_truth(s, t)]  # target mesh frame
        sym = symmetry_group(t.category, t.shape_params)
        for m in METHODS:
            t0 = time.perf_counter()
            idx = predict(m, model, rs, rt)
            if m == "network":
                t_net += time.perf_counter() - t0
            errors[m].append(pair_error(t.points[idx], gt, sym))
    angles = canonical_angles(model, train, test, rng)
    return CategoryReport(train[0].category, len(pairs), errors, angles, t_net / max(len(pairs), 1))


def self_consistency(model: Canonicaliser, clouds: list[ObjectCloud], seed: int = 0, max_pairs: int = 24
                     ) -> dict[str, float]:
    """Quality figures that need no ground truth (real mesh libraries): mean distance from each
    mapped source point's refined position to its target point, mean confidence, and how often
    mapping A -> B -> A returns to the start (within 0.05 normalised units)."""
    rng = np.random.default_rng(seed)
    pairs = [(a, b) for i, a in enumerate(clouds) for b in clouds[i + 1:]][:max_pairs]
    conf, cycle = [], []
    for a, b in pairs:
        Ra, Rb = random_rotations(rng, 2)
        ra, rb = a.rotated(Ra), b.rotated(Rb)
        ab = correspond(model, ra.points, ra.normals, rb.points, rb.normals)
        ba = correspond(model, rb.points, rb.normals, ra.points, ra.normals)
        back = ba.target_index[ab.target_index]
        conf.append(float(ab.confidence.mean()))
        cycle.append(float((np.linalg.norm(a.points[back] - a.points, axis=1) < 0.05).mean()))
    return {"pairs": len(pairs), "mean_confidence": float(np.mean(conf)) if conf else float("nan"),
            "cycle_consistency": float(np.mean(cycle)) if cycle else float("nan")}


def format_table(reports: list[CategoryReport]) -> str:
    """The per-category table of the issue, as Markdown."""
    lines = ["| category | pairs | " + " | ".join(METHODS) + " | best baseline / network | canonical angle median / max (deg) |",
             "|" + "---|" * (len(METHODS) + 4)]
    for rep in reports:
        best = min(rep.mean(b) for b in BASELINES)
        a = np.array(rep.canonical_angles_deg)
        lines.append(f"| {rep.category} | {rep.pairs} | " + " | ".join(f"{rep.mean(m):.4f}" for m in METHODS)
                     + f" | {best / rep.mean('network'):.1f}x | {np.median(a):.1f} / {a.max():.1f} |")
    return "\n".join(lines)
