"""The canonicaliser: a PointNet encoder and an MLP head predicting a rotation (6D -> matrix) that
brings any instance of a category, in any orientation, into one shared canonical frame.

The network sees the cloud after a PCA pre-alignment, which removes the continuous part of the
orientation equivariantly; it learns what PCA cannot decide (axis signs and orderings, the
orientation within degenerate principal planes). The canonicalising rotation of a cloud x is
C(x) = g(F(x) x) @ F(x), with F the PCA frame and g the network, so C(x R^T) = C(x) R^T.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ..rotation import rot6d_to_matrix_torch
from .frames import cube_rotations, pca_frame


@dataclass(frozen=True)
class CanonicaliserConfig:
    width: int = 128  # feature width of the point MLP (64 -> width -> 2 width)
    head: int = 128  # hidden width of the rotation head
    points: int = 512  # points per cloud fed to the network


class Canonicaliser(nn.Module):
    """g: a PCA-aligned cloud -> canonicalising rotation.

    Two heads on one PointNet encoder: ``flip`` scores the 24 rotations of the cube (the discrete
    part PCA leaves open: axis signs and orderings), ``residual`` predicts a small 6D rotation
    applied after the chosen flip (continuous leftovers, such as the orientation within a
    degenerate principal plane). cloud: (N, P, 6) points and normals."""

    def __init__(self, config: CanonicaliserConfig = CanonicaliserConfig()):
        super().__init__()
        self.config = config
        w = config.width
        self.point_mlp = nn.Sequential(
            nn.Conv1d(6, 64, 1), nn.ReLU(), nn.Conv1d(64, w, 1), nn.ReLU(), nn.Conv1d(w, 2 * w, 1))
        self.flip_head = nn.Sequential(nn.Linear(2 * w, config.head), nn.ReLU(), nn.Linear(config.head, 24))
        self.residual_head = nn.Sequential(nn.Linear(2 * w, config.head), nn.ReLU(), nn.Linear(config.head, 6))
        # the residual starts at the identity
        nn.init.zeros_(self.residual_head[-1].weight)
        with torch.no_grad():
            self.residual_head[-1].bias.copy_(torch.tensor([1.0, 0, 0, 0, 1.0, 0]))
        self.register_buffer("cube", torch.from_numpy(cube_rotations()).float())

    def encode(self, cloud: torch.Tensor) -> torch.Tensor:
        return self.point_mlp(cloud.transpose(1, 2)).max(dim=2).values  # (N, 2w)

    def flip_logits(self, cloud: torch.Tensor) -> torch.Tensor:
        """(N, P, 6) -> (N, 24) scores of the cube rotations."""
        return self.flip_head(self.encode(cloud))

    def residual(self, cloud: torch.Tensor) -> torch.Tensor:
        """(N, P, 6) already flipped -> (N, 3, 3)."""
        return rot6d_to_matrix_torch(self.residual_head(self.encode(cloud)))

    def forward(self, cloud: torch.Tensor) -> torch.Tensor:
        """(N, P, 6) -> (N, 3, 3): g = residual @ flip."""
        Q = self.cube[self.flip_logits(cloud).argmax(dim=1)]  # (N, 3, 3)
        flipped = rotate_features(cloud, Q)
        return self.residual(flipped) @ Q


def rotate_features(cloud: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """Turn (N, P, 6) points-and-normals features by R (N, 3, 3)."""
    Rt = R.transpose(1, 2)
    return torch.cat([cloud[..., :3] @ Rt, cloud[..., 3:] @ Rt], dim=-1)


def prealign(points: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """PCA frame F (3, 3) of a cloud and the aligned (P, 6) features [F (p - mean), F n]."""
    F = pca_frame(points)
    c = points - points.mean(0)
    return F, np.concatenate([c @ F.T, normals @ F.T], 1)


def canonical_rotation(model: Canonicaliser, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """C (3, 3) such that (points - mean) @ C.T is the cloud in the canonical frame.

    points, normals: (P, 3). The network sees ``config.points`` of them chosen by index (the same
    points whatever the orientation, so equivariance is exact)."""
    points, normals = np.asarray(points, float), np.asarray(normals, float)
    F, _ = prealign(points, normals)
    idx = subsample_index(len(points), model.config.points)
    c = points[idx] - points.mean(0)
    feats = np.concatenate([c @ F.T, normals[idx] @ F.T], 1)
    with torch.no_grad():
        g = model(torch.from_numpy(feats[None]).float())[0].double().numpy()
    return g @ F


def subsample_index(n: int, k: int) -> np.ndarray:
    """k indices spread evenly over range(n) (all of them when n <= k)."""
    return np.arange(n) if n <= k else np.linspace(0, n - 1, k).round().astype(int)


