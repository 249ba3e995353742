"""Dense correspondence between two objects of a category: canonicalise both, settle the remaining
discrete ambiguity and refine rigidly (ICP), then account for the difference in shape with
an affine ICP in the canonical frame. (Non-rigid coherent point drift was measured too: against the
parametric ground truth it made every category worse than the affine fit, by 2-8x.)"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .frames import _check_cloud, cube_rotations, kabsch, pca_frame, rotation_angle
from .model import Canonicaliser, canonical_rotation, subsample_index


@dataclass(frozen=True)
class CorrespondenceResult:
    """For each of the P source samples: its corresponding target sample."""

    target_index: np.ndarray  # (P,) index into the target's samples
    target_points: np.ndarray  # (P, 3) in the target's input frame
    target_normals: np.ndarray  # (P, 3)
    confidence: np.ndarray  # (P,) in [0, 1]
    rotation: np.ndarray  # (3, 3) rigid source -> target rotation found before the affine step


def _chamfer_np(a: np.ndarray, b: np.ndarray, tree_b: cKDTree) -> float:
    return float(np.mean(tree_b.query(a)[0] ** 2) + np.mean(cKDTree(a).query(b)[0] ** 2))


def rigid_refine(src: np.ndarray, tgt: np.ndarray, iterations: int = 15) -> tuple[np.ndarray, np.ndarray]:
    """Best of the 24 cube rotations by chamfer, then ICP. Returns (R, t) with tgt ~ src @ R.T + t."""
    tree = cKDTree(tgt)
    cands = cube_rotations()
    scores = np.array([_chamfer_np(src @ Q.T, tgt, tree) for Q in cands])
    # the first of the (near-)best: a symmetric shape ties several rotations, and rounding noise
    # must not decide between them
    best = int(np.flatnonzero(scores <= scores.min() * (1 + 1e-6) + 1e-12)[0])
    R, t = cands[best], np.zeros(3)
    for _ in range(iterations):
        moved = src @ R.T + t
        _, idx = tree.query(moved)
        R, t = kabsch(src, tgt[idx])
    return R, t


def affine_refine(src: np.ndarray, tgt: np.ndarray, iterations: int = 20, keep: float = 1.0
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Affine ICP (A, t) with tgt ~ src @ A.T + t, on nearest pairs in both directions: absorbs
    differences of proportion between instances. ``keep`` < 1 fits only that fraction of each
    direction's closest pairs (a trimmed fit: parts one shape has and the other lacks, such as a
    chair's back against a stool, do not pull the fit)."""
    if not 0 < keep <= 1:
        raise ValueError(f"keep: must be in (0, 1], got {keep}")
    tree = cKDTree(tgt)
    A, t = np.eye(3), np.zeros(3)
    for _ in range(iterations):
        moved = src @ A.T + t
        di, i = tree.query(moved)
        dj, j = cKDTree(moved).query(tgt)
        si, sj = _closest(di, keep), _closest(dj, keep)
        a = np.concatenate([src[si], src[j[sj]]])
        b = np.concatenate([tgt[i[si]], tgt[sj]])
        sol, *_ = np.linalg.lstsq(np.concatenate([a, np.ones((len(a), 1))], 1), b, rcond=None)
        A, t = sol[:3].T, sol[3]
    return A, t


def _closest(d: np.ndarray, keep: float) -> np.ndarray:
    """Indices of the ``keep`` fraction of smallest distances d (all of them, in order, for 1)."""
    if keep >= 1:
        return np.arange(len(d))
    return np.argsort(d, kind="stable")[: max(1, int(round(keep * len(d))))]


def trimmed_chamfer(a: np.ndarray, b: np.ndarray, keep: float) -> float:
    """Chamfer distance (squared, both directions) over the ``keep`` fraction of closest pairs of
    each direction. a (P, 3), b (Q, 3)."""
    da, db = cKDTree(b).query(a)[0], cKDTree(a).query(b)[0]
    return float(np.mean(da[_closest(da, keep)] ** 2) + np.mean(db[_closest(db, keep)] ** 2))


def yaw_kabsch(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rotation about +y and translation (R, t) with b ~ a @ R.T + t. a, b (P, 3).
    The angle is the closed form of the 2-D Procrustes problem in the x-z plane."""
    ca, cb = a.mean(0), b.mean(0)
    x, y = a - ca, b - cb
    # R_y(th) x . y = cos(th) (x_x y_x + x_z y_z) + sin(th) (x_z y_x - x_x y_z), largest at atan2
    th = np.arctan2(np.sum(x[:, 2] * y[:, 0] - x[:, 0] * y[:, 2]), np.sum(x[:, 0] * y[:, 0] + x[:, 2] * y[:, 2]))
    c, s_ = np.cos(th), np.sin(th)
    R = np.array([[c, 0.0, s_], [0.0, 1.0, 0.0], [-s_, 0.0, c]])
    return R, cb - ca @ R.T


UPRIGHT_STARTS = 8  # headings (every 45 degrees) an upright fit starts from


def partial_refine(src: np.ndarray, tgt: np.ndarray, keep: float = 0.8, iterations: int = 15,
                   distinct_deg: float = 5.0, upright: bool = False
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Fit for two shapes of different categories, whose canonical frames need not meet: rigid ICP
    from every one of the 24 cube rotations, a trimmed affine fit (``keep``) after each distinct
    result, and the one whose trimmed chamfer is lowest. Returns (R, t, A, ta): tgt ~ (src @ R.T +
    t) @ A.T + ta. src (P, 3), tgt (Q, 3) in the canonical frames. ``upright``: src and tgt are in
    frames whose +y is up for both (their libraries' up), and the rigid part only turns about it
    (from :data:`UPRIGHT_STARTS` headings, :func:`yaw_kabsch`): a chair's seat then meets a
    stool's seat, not its side -- the best rigid fit of two categories' shapes can lie 80 degrees
    off upright, and its contacts land on the wrong part.

    Choosing after the affine fit compares the candidates once their proportions are matched;
    the trimmed measures let a part with no counterpart (a chair's back) count against none."""
    tree = cKDTree(tgt)
    rigid: list[tuple[np.ndarray, np.ndarray]] = []
    if upright:
        yaw = 2 * np.pi * np.arange(UPRIGHT_STARTS) / UPRIGHT_STARTS
        starts, fit = [np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
                       for a in yaw], yaw_kabsch
    else:
        starts, fit = list(cube_rotations()), kabsch
    for Q in starts:
        R, t = Q, np.zeros(3)
        for _ in range(iterations):
            _, idx = tree.query(src @ R.T + t)
            R, t = fit(src, tgt[idx])
        if all(np.degrees(rotation_angle(R.T @ R2)) > distinct_deg for R2, _ in rigid):
            rigid.append((R, t))
    best, best_score = None, np.inf
    for R, t in rigid:
        moved = src @ R.T + t
        A, ta = affine_refine(moved, tgt, keep=keep)
        score = trimmed_chamfer(moved @ A.T + ta, tgt, keep)
        if score < best_score - 1e-12:  # the first of equals: rounding noise must not decide
            best, best_score = (R, t, A, ta), score
    return best


_SAME = object()


def correspond(model: Canonicaliser | None, src_points: np.ndarray, src_normals: np.ndarray,
               tgt_points: np.ndarray, tgt_normals: np.ndarray, refine: bool = True,
               target_model: Canonicaliser | None = _SAME,  # type: ignore[assignment]
               partial: bool = False, upright: bool = False) -> CorrespondenceResult:
    """Corresponding target samples for every source sample.

    src_points/normals (P, 3), tgt_points/normals (Q, 3): normalised clouds (AABB centred, diagonal
    1) in any orientation. ``model`` None canonicalises by the sign-fixed PCA frame alone;
    ``refine`` False stops after canonicalisation (nearest points in the canonical frame); else the
    source is fitted to the target in the canonical frame -- best cube rotation, rigid ICP, then
    affine ICP for the difference in shape -- before taking nearest points. ``target_model``
    canonicalises the target when it belongs to another category than the source. ``partial``
    (for objects of two categories: frames that need not meet, parts one object lacks) searches
    every cube rotation with trimmed fits (:func:`partial_refine`) instead of taking the best
    rotation by plain chamfer before refining. ``upright`` (with ``partial``): the two clouds'
    +y is up for both (meshes are stored y-up, as their libraries say), so the fit is searched in
    those frames, turning only about +y (:func:`partial_refine`), and the models are not used.
    """
    sp, sn = _check_cloud("src_points", src_points), np.asarray(src_normals, float)
    tp, tn = _check_cloud("tgt_points", tgt_points), np.asarray(tgt_normals, float)
    if sn.shape != sp.shape or tn.shape != tp.shape:
        raise ValueError("normals: must have the same shape as their points")
    if partial and upright:
        Cs = Ct = np.eye(3)
    else:
        Cs = canonical_rotation(model, sp, sn) if model is not None else pca_frame(sp)
        tmodel = model if target_model is _SAME else target_model
        Ct = canonical_rotation(tmodel, tp, tn) if tmodel is not None else pca_frame(tp)
    ys = (sp - sp.mean(0)) @ Cs.T
    yt = (tp - tp.mean(0)) @ Ct.T
    R = np.eye(3)
    if refine:
        sub_s, sub_t = subsample_index(len(ys), 1024), subsample_index(len(yt), 1024)
        if partial:
            R, t, A, ta = partial_refine(ys[sub_s], yt[sub_t], upright=upright)
            ys = ys @ R.T + t
        else:
            R, t = rigid_refine(ys[sub_s], yt[sub_t])
            ys = ys @ R.T + t
            A, ta = affine_refine(ys[sub_s], yt[sub_t])
        ys = ys @ A.T + ta
    dist, idx = cKDTree(yt).query(ys)
    rot_total = Ct.T @ R @ Cs  # source input frame -> target input frame (rigid part)
    agree = np.clip(np.sum((sn @ rot_total.T) * tn[idx], 1), 0, 1)
    conf = np.exp(-np.square(dist / 0.02) / 2) * agree
    return CorrespondenceResult(idx, tp[idx], tn[idx], conf, rot_total)
