"""SMPL-H joints through the ``smplx`` package, only when the user gives a model folder.

The model files are licensed and never shipped or downloaded; without them, sources must bring
precomputed joints.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


class SmplhUnavailable(ValueError):
    """Neither precomputed joints nor a usable SMPL-H model folder."""


def smplh_joints(model_dir: str | Path, poses: np.ndarray, betas: np.ndarray, trans: np.ndarray,
                 gender: str = "neutral") -> np.ndarray:
    """Joint positions (T, 52, 3) of SMPL-H from poses (T, 156) axis-angle (global orient, 21 body,
    30 hand joints), betas (B,), trans (T, 3)."""
    try:
        import smplx
        import torch
    except ImportError:
        raise SmplhUnavailable("computing joints from SMPL-H needs the 'smplx' package "
                               "(pip install 'light-hoi[smplh]')") from None
    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        raise SmplhUnavailable(f"SMPL-H model folder not found: {model_dir}")
    poses = np.asarray(poses, dtype=np.float32)
    if poses.ndim != 2 or poses.shape[1] != 156:
        raise ValueError(f"poses: expected shape (T, 156), got {poses.shape}")
    T = poses.shape[0]
    b = np.asarray(betas, dtype=np.float32).ravel()
    try:
        model = smplx.create(str(model_dir), model_type="smplh", gender=gender or "neutral",
                             num_betas=len(b), use_pca=False, batch_size=T)
    except Exception as exc:
        raise SmplhUnavailable(f"cannot load SMPL-H from {model_dir}: {exc}") from None
    with torch.no_grad():
        out = model(
            betas=torch.from_numpy(np.tile(b, (T, 1))),
            global_orient=torch.from_numpy(poses[:, :3]),
            body_pose=torch.from_numpy(poses[:, 3:66]),
            left_hand_pose=torch.from_numpy(poses[:, 66:111]),
            right_hand_pose=torch.from_numpy(poses[:, 111:156]),
            transl=torch.from_numpy(np.asarray(trans, dtype=np.float32)),
        )
    return out.joints[:, :52].numpy().astype(np.float64)
