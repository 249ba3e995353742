"""Skeleton-consistent joints after sampling (``light-hoi sample --skeleton-fit OUT``): the raw
joints moved as little as possible (least squares over every joint of every frame) so that each
bone has one given length in every frame, as a joints-to-body fit holds a sampled motion to one
body. The raw samples stay what the model made; the fitted ones are a second dataset, evaluated
beside them.

The fit is exact in the bone lengths by construction: the joints are written as the root's
position plus, down the tree, each bone's length times a unit direction, and the root positions
and the directions are what L-BFGS moves (from the raw joints' own root and bone directions,
which is forward kinematics with the given lengths: already exact, not yet closest). Frames are
independent, so many motions are fitted in one problem.

Shapes: T frames, J joints (52 for SMPL-H, :data:`pipeline.skeleton.PARENTS`), J - 1 bones in the
order of :data:`pipeline.skeleton.BONES` (bone j - 1 joins joint j to its parent).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from pipeline.skeleton import PARENTS


@dataclass(frozen=True)
class SkeletonFit:
    joints: np.ndarray  # (T, J, 3) float32: every bone of the given length in every frame
    lengths: np.ndarray  # (T, J - 1) the bone lengths held (metres)
    moved_mean: float  # mean distance a joint moved (metres)
    moved_max: float  # largest distance a joint moved (metres)


def _check(joints: np.ndarray, lengths: np.ndarray | None, parents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    parents = np.asarray(parents, dtype=np.int64)
    J = len(parents)
    if parents.ndim != 1 or J < 2 or parents[0] != -1 or not all(0 <= parents[j] < j for j in range(1, J)):
        raise ValueError("parents: expected (J,) with parents[0] = -1 and 0 <= parents[j] < j")
    joints = np.asarray(joints, dtype=np.float64)
    if joints.ndim != 3 or joints.shape[1:] != (J, 3) or len(joints) == 0:
        raise ValueError(f"joints: expected shape (T, {J}, 3) with T >= 1, got {joints.shape}")
    if not np.isfinite(joints).all():
        raise ValueError("joints: not finite")
    bones = np.linalg.norm(joints[:, 1:] - joints[:, parents[1:]], axis=-1)  # (T, J - 1)
    if lengths is None:
        lengths = np.median(bones, axis=0)
    lengths = np.asarray(lengths, dtype=np.float64)
    if lengths.shape == (J - 1,):
        lengths = np.broadcast_to(lengths, bones.shape)
    if lengths.shape != bones.shape:
        raise ValueError(f"lengths: expected shape ({J - 1},) or ({len(joints)}, {J - 1}), got {lengths.shape}")
    if not (np.isfinite(lengths).all() and (lengths > 0).all()):
        raise ValueError("lengths: every bone length must be finite and > 0")
    return joints, np.array(lengths)  # a writable copy


def _forward(root: torch.Tensor, directions: torch.Tensor, lengths: torch.Tensor, parents: np.ndarray) -> torch.Tensor:
    """Joints (T, J, 3) from root positions (T, 3), bone directions (T, J - 1, 3; any length, made
    unit) and bone lengths (T, J - 1), parents before children."""
    unit = directions / directions.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    offsets = unit * lengths[..., None]
    out = [root]
    for j in range(1, len(parents)):
        out.append(out[parents[j]] + offsets[:, j - 1])
    return torch.stack(out, dim=1)


def fit_skeleton(joints: np.ndarray, lengths: np.ndarray | None = None, parents: np.ndarray = PARENTS,
                 iterations: int = 200) -> SkeletonFit:
    """The joints closest to ``joints`` (T, J, 3; metres) in the sum of squared distances whose
    bone j - 1 (joint j to ``parents[j]``) has length ``lengths[..., j - 1]`` in every frame.
    ``lengths``: (J - 1,) for every frame, (T, J - 1) per frame, or None for each bone's median
    over the frames. ``iterations``: L-BFGS's cap (a motion's fit converges in far fewer; the
    lengths are exact whatever it reaches). ValueError naming a bad input."""
    raw, L = _check(joints, lengths, parents)
    parents = np.asarray(parents, dtype=np.int64)
    target = torch.from_numpy(raw)
    d0 = raw[:, 1:] - raw[:, parents[1:]]
    flat = np.linalg.norm(d0, axis=-1) < 1e-9  # a bone of no length has no direction: start it upward
    d0[flat] = (0.0, 0.0, 1.0)
    root = torch.tensor(raw[:, 0], requires_grad=True)
    directions = torch.tensor(d0, requires_grad=True)
    lengths_t = torch.from_numpy(L)
    opt = torch.optim.LBFGS([root, directions], lr=1.0, max_iter=iterations, history_size=20,
                            tolerance_grad=1e-12, tolerance_change=1e-16, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = ((_forward(root, directions, lengths_t, parents) - target) ** 2).sum()
        loss.backward()
        return loss

    with torch.enable_grad():
        opt.step(closure)
    with torch.no_grad():
        fitted = _forward(root, directions, lengths_t, parents).numpy()
    moved = np.linalg.norm(fitted - raw, axis=-1)
    return SkeletonFit(fitted.astype(np.float32), L.copy(), float(moved.mean()), float(moved.max()))
