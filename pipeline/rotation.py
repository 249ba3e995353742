"""The one home of rotation conversions (DESIGN §3). numpy, float64 in, same dtype out.

Conventions: rotation matrices act on column vectors (world = R @ p + t). The 6D representation
(Zhou et al. 2019) is the first two *columns* of R, concatenated: [R[:, 0], R[:, 1]]. Quaternions are
(w, x, y, z). Axis-angle is a 3-vector whose norm is the angle in radians.
"""

from __future__ import annotations

import numpy as np


def _check(name: str, x: np.ndarray, tail: tuple[int, ...]) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.shape[x.ndim - len(tail):] != tail or x.ndim < len(tail):
        raise ValueError(f"{name}: expected shape (..., {', '.join(map(str, tail))}), got {x.shape}")
    return x


def matrix_to_rot6d(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 6): first column, then second column."""
    R = _check("R", R, (3, 3))
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def rot6d_to_matrix(d6: np.ndarray) -> np.ndarray:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt on the two columns (exact for valid input)."""
    d6 = _check("rot6d", d6, (6,))
    a, b = d6[..., :3], d6[..., 3:]
    c0 = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)
    b = b - np.sum(c0 * b, axis=-1, keepdims=True) * c0
    c1 = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), 1e-12)
    c2 = np.cross(c0, c1)
    return np.stack([c0, c1, c2], axis=-1)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (w, x, y, z), any norm > 0 -> (..., 3, 3)."""
    q = _check("quat", q, (4,))
    q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), 1e-12)
    w, x, y, z = np.moveaxis(q, -1, 0)
    R = np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], axis=-1)
    return R.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 4) unit quaternions (w, x, y, z) with w >= 0."""
    R = _check("R", R, (3, 3))
    m = R.reshape(-1, 3, 3)
    tr = np.trace(m, axis1=1, axis2=2)
    # Choose the numerically largest of 4w^2, 4x^2, 4y^2, 4z^2 per matrix.
    cand = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    k = np.argmax(cand, axis=1)
    q = np.empty((m.shape[0], 4))
    for i in range(4):
        s = k == i
        if not s.any():
            continue
        r = m[s]
        if i == 0:
            t = np.sqrt(np.maximum(1 + r[:, 0, 0] + r[:, 1, 1] + r[:, 2, 2], 1e-18)) * 2
            q[s] = np.stack([t / 4, (r[:, 2, 1] - r[:, 1, 2]) / t, (r[:, 0, 2] - r[:, 2, 0]) / t,
                             (r[:, 1, 0] - r[:, 0, 1]) / t], 1)
        elif i == 1:
            t = np.sqrt(np.maximum(1 + r[:, 0, 0] - r[:, 1, 1] - r[:, 2, 2], 1e-18)) * 2
            q[s] = np.stack([(r[:, 2, 1] - r[:, 1, 2]) / t, t / 4, (r[:, 0, 1] + r[:, 1, 0]) / t,
                             (r[:, 0, 2] + r[:, 2, 0]) / t], 1)
        elif i == 2:
            t = np.sqrt(np.maximum(1 - r[:, 0, 0] + r[:, 1, 1] - r[:, 2, 2], 1e-18)) * 2
            q[s] = np.stack([(r[:, 0, 2] - r[:, 2, 0]) / t, (r[:, 0, 1] + r[:, 1, 0]) / t, t / 4,
                             (r[:, 1, 2] + r[:, 2, 1]) / t], 1)
        else:
            t = np.sqrt(np.maximum(1 - r[:, 0, 0] - r[:, 1, 1] + r[:, 2, 2], 1e-18)) * 2
            q[s] = np.stack([(r[:, 1, 0] - r[:, 0, 1]) / t, (r[:, 0, 2] + r[:, 2, 0]) / t,
                             (r[:, 1, 2] + r[:, 2, 1]) / t, t / 4], 1)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(R.shape[:-2] + (4,))


def axis_angle_to_matrix(aa: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle -> (..., 3, 3) (Rodrigues)."""
    aa = _check("axis_angle", aa, (3,))
    theta = np.linalg.norm(aa, axis=-1, keepdims=True)
    half = theta / 2
    # sin(half)/theta, with its limit 1/2 at theta -> 0
    scale = np.where(theta > 1e-8, np.sin(half) / np.maximum(theta, 1e-12), 0.5 - theta**2 / 48)
    q = np.concatenate([np.cos(half), aa * scale], axis=-1)
    return quat_to_matrix(q)


def matrix_to_axis_angle(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 3) axis-angle with angle in [0, pi]."""
    q = matrix_to_quat(R)
    w = np.clip(q[..., :1], -1.0, 1.0)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2 * np.arctan2(s, w)
    scale = np.where(s > 1e-8, angle / np.maximum(s, 1e-12), 2.0 + 2 * s**2 / 3)
    return v * scale


def rotation_about_y(angle: np.ndarray) -> np.ndarray:
    """(...) yaw angles (radians, counter-clockwise seen from above) -> (..., 3, 3)."""
    a = np.asarray(angle, dtype=np.float64)
    c, s, z, o = np.cos(a), np.sin(a), np.zeros_like(a), np.ones_like(a)
    return np.stack([c, z, s, z, o, z, -s, z, c], axis=-1).reshape(a.shape + (3, 3))


def rotation_about_axis(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Unit ``axis`` (..., 3) and ``angle`` (...) -> (..., 3, 3)."""
    axis = _check("axis", axis, (3,))
    axis = axis / np.maximum(np.linalg.norm(axis, axis=-1, keepdims=True), 1e-12)
    return axis_angle_to_matrix(axis * np.asarray(angle, dtype=np.float64)[..., None])


Z_UP_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
"""Rotation taking a z-up frame to this project's y-up frame: (x, y, z) -> (x, z, -y)."""


# --------------------------------------------------------------------------- torch (differentiable)
def smallest_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotations (..., 3, 3) taking the directions a (..., 3) onto b (..., 3) (half a
    turn about an axis normal to a where they are opposite)."""
    a = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)
    b = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), 1e-12)
    v = np.cross(a, b)
    c = np.sum(a * b, -1)
    K = np.zeros(a.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    K = K - np.swapaxes(K, -1, -2)
    R = np.eye(3) + K + (K @ K) / np.maximum(1 + c, 1e-9)[..., None, None]
    # opposite vectors: half a turn about any axis perpendicular to a
    flip = c < -1 + 1e-6
    if flip.any():
        perp = np.cross(a[flip], np.eye(3)[np.argmin(np.abs(a[flip]), -1)])
        perp /= np.linalg.norm(perp, axis=-1, keepdims=True)
        R[flip] = 2 * perp[..., :, None] * perp[..., None, :] - np.eye(3)
    return R


# The same conventions on torch tensors, for the optimisers (correspondence, retargeting). torch is
# imported only when they are called.


def rot6d_to_matrix_torch(d6):
    """Tensor (..., 6) -> (..., 3, 3): Gram-Schmidt on the two columns, as :func:`rot6d_to_matrix`."""
    import torch

    a, b = d6[..., :3], d6[..., 3:]
    c0 = a / a.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    b = b - (c0 * b).sum(-1, keepdim=True) * c0
    c1 = b / b.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    c2 = torch.cross(c0, c1, dim=-1)
    return torch.stack([c0, c1, c2], dim=-1)


def matrix_to_rot6d_torch(R):
    """Tensor (..., 3, 3) -> (..., 6): first column, then second column."""
    import torch

    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def axis_angle_to_matrix_torch(aa):
    """Tensor (..., 3) axis-angle -> (..., 3, 3) (Rodrigues), smooth through angle 0."""
    import torch

    theta2 = (aa * aa).sum(-1, keepdim=True)
    theta = theta2.clamp_min(1e-12).sqrt()
    small = theta2 < 1e-8
    # cos t, sin(t)/t and (1 - cos t)/t^2 with their series near 0
    cos = torch.cos(theta)
    c = torch.where(small, 1 - theta2 / 2, cos)
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - cos) / theta2.clamp_min(1e-12))
    x, y, z = aa.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(aa.shape[:-1] + (3, 3))
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device)
    # K K = w w^T - t^2 I, so R = I + a K + b K K = cos(t) I + a K + b w w^T (no matrix product)
    return c[..., None] * eye + a[..., None] * K + b[..., None] * (aa[..., :, None] * aa[..., None, :])
