"""Contacts of a source sequence and their images on the target object (FACTS §4, step 2).

Shapes: T frames, C contacts (one per contact (frame, joint)), P surface samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..contacts import CONTACT_THRESHOLD, MeshQuery, to_object_frame
from ..correspondence.dense import CorrespondenceResult
from ..objects import PreparedObject
from ..rotation import smallest_rotation


@dataclass(frozen=True)
class SourceContacts:
    """Every (frame, joint) closer than the threshold to the source surface.

    All points and normals are in the source object's mesh frame."""

    frames: np.ndarray  # (C,) int
    joints: np.ndarray  # (C,) int
    points: np.ndarray  # (C, 3) nearest source-surface point
    normals: np.ndarray  # (C, 3) unit outward normal there
    distance: np.ndarray  # (C,) signed joint-to-surface distance (negative inside)
    distances: np.ndarray  # (T, 52) signed distance of every joint in every frame

    @property
    def count(self) -> int:
        return len(self.frames)

    def mask(self) -> np.ndarray:
        """(T, 52) bool: the contact entries."""
        m = np.zeros(self.distances.shape, dtype=bool)
        m[self.frames, self.joints] = True
        return m


def source_contacts(joints: np.ndarray, obj_R: np.ndarray, obj_t: np.ndarray, query: MeshQuery,
                    threshold: float = CONTACT_THRESHOLD) -> SourceContacts:
    """Contacts of a sequence: joints (T, 52, 3), object pose R (T, 3, 3), t (T, 3), ``query`` on
    the source mesh. A joint within ``threshold`` metres of the surface (or inside) is in contact."""
    J = np.asarray(joints, dtype=np.float64)
    if J.ndim != 3 or J.shape[1:] != (52, 3):
        raise ValueError(f"joints: expected shape (T, 52, 3), got {J.shape}")
    if np.shape(obj_R) != (len(J), 3, 3) or np.shape(obj_t) != (len(J), 3):
        raise ValueError(f"obj_R, obj_t: expected shapes ({len(J)}, 3, 3) and ({len(J)}, 3), "
                         f"got {np.shape(obj_R)} and {np.shape(obj_t)}")
    local = to_object_frame(J, np.asarray(obj_R, float), np.asarray(obj_t, float))  # (T, 52, 3)
    dist = query.signed_distance(local).astype(np.float64)
    t_idx, j_idx = np.nonzero(dist < threshold)
    if len(t_idx):
        pts, nrm = query.closest(local[t_idx, j_idx])
    else:
        pts, nrm = np.zeros((0, 3)), np.zeros((0, 3))
    return SourceContacts(t_idx, j_idx, np.asarray(pts, float), np.asarray(nrm, float),
                          dist[t_idx, j_idx], dist)


@dataclass(frozen=True)
class MappedContacts:
    """The source contact points carried to the target surface (target mesh frame)."""

    points: np.ndarray  # (C, 3)
    normals: np.ndarray  # (C, 3)
    confidence: np.ndarray  # (C,) of the correspondences used, in [0, 1]


def map_points(points: np.ndarray, source: PreparedObject, target: PreparedObject,
               corr: CorrespondenceResult, target_query: MeshQuery, k: int = 4) -> MappedContacts:
    """Carry source-surface points (C, 3, source mesh frame) to the target surface.

    ``corr`` maps each of the source's P surface samples to a target sample (computed on the
    normalised clouds of :func:`pipeline.correspondence.cloud_of`). A point takes the
    inverse-distance-weighted mean over its ``k`` nearest source samples of (the sample's image +
    the point's offset from the sample, carried by the correspondence's rigid rotation and the
    ratio of the two normalisations), projected back onto the target surface, where its normal
    is read. The identity correspondence maps every point to itself."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(corr.target_index) != len(source.surface_points):
        raise ValueError(f"corr: maps {len(corr.target_index)} samples, the source has "
                         f"{len(source.surface_points)}")
    if len(p) == 0:
        return MappedContacts(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
    k = min(k, len(source.surface_points))
    samples = source.surface_points.astype(np.float64)
    d, nn = cKDTree(samples).query(p, k=k)
    d, nn = d.reshape(len(p), k), nn.reshape(len(p), k)
    w = 1.0 / (d + 1e-4)
    w /= w.sum(1, keepdims=True)
    carry = np.asarray(corr.rotation, float) * (source.norm_scale / target.norm_scale)
    images = target.surface_points.astype(np.float64)[corr.target_index[nn]]  # (C, k, 3)
    images = images + (p[:, None, :] - samples[nn]) @ carry.T
    mean = np.einsum("ck,ckd->cd", w, images)
    snapped, normals = target_query.closest(mean)
    conf = np.einsum("ck,ck->c", w, np.asarray(corr.confidence, float)[nn])
    return MappedContacts(np.asarray(snapped, float), np.asarray(normals, float), conf)


def spread(points: np.ndarray) -> float:
    """RMS distance of points (C, 3) to their centroid; 0 for fewer than 2 points."""
    p = np.asarray(points, dtype=np.float64)
    return float(np.sqrt(((p - p.mean(0)) ** 2).sum(1).mean())) if len(p) > 1 else 0.0


def degenerate_reason(contacts: SourceContacts, mapped: MappedContacts, source: PreparedObject,
                      target: PreparedObject, min_spread_ratio: float, min_confidence: float) -> str | None:
    """Why the mapped contacts cannot be trusted, or None.

    Degenerate: the mapped contact points collapse (their spread, in each object's normalised
    units, falls below ``min_spread_ratio`` of the source's while the source's contacts are spread
    out), or the correspondences used are not confident."""
    if contacts.count == 0:
        return None
    src = spread(contacts.points) * source.norm_scale
    tgt = spread(mapped.points) * target.norm_scale
    if src > 0.05 and tgt < min_spread_ratio * src:
        return (f"degenerate correspondence: contact points collapse on the target "
                f"(spread {tgt:.3f} vs {src:.3f} on the source)")
    conf = float(mapped.confidence.mean())
    if conf < min_confidence:
        return f"degenerate correspondence: mean confidence {conf:.3f} < {min_confidence}"
    return None


def contact_offsets(joints_local: np.ndarray, contacts: SourceContacts, mapped: MappedContacts,
                    Q: np.ndarray) -> np.ndarray:
    """Where each contact joint sits relative to its mapped target point, target mesh frame (C, 3).

    The source offset (joint minus nearest surface point, source frame; joints_local (C, 3)) is
    turned by the rigid correspondence rotation Q and then by the smallest rotation taking the
    turned source normal onto the target normal: a joint that hovered 1 cm above a face hovers
    1 cm above the corresponding face, one beside an edge stays beside it."""
    off = (np.asarray(joints_local, float) - contacts.points) @ Q.T
    return np.einsum("cij,cj->ci", smallest_rotation(contacts.normals @ Q.T, mapped.normals), off)
