"""Retarget (source sequence, target object) pairs: contacts -> mapping -> initial placement ->
batched optimisation -> metrics -> quality gate -> an augmented dataset row.

Shapes: T frames, 52 joints, K capsules, P points.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from schemas.recipe import QualitySpec

from .. import metrics
from ..body import CAPSULE_JOINTS, capsule_radii, segment_distance
from ..contacts import (
    MeshQuery,
    joint_object_distances,
    to_object_frame,
)
from ..correspondence.clouds import cloud_of
from ..correspondence.dense import CorrespondenceResult, correspond
from ..correspondence.model import Canonicaliser
from ..objects import PreparedObject
from ..records import Provenance, Quality, SequenceRecord, measured_record
from ..skeleton import HAND_JOINTS, NUM_JOINTS, hand_rotation_scalars
from ..version import code_version
from .config import RetargetConfig
from .contacts import (
    SourceContacts,
    contact_offsets,
    degenerate_reason,
    map_points,
    source_contacts,
)
from .gate import gate_reasons
from .kinematics import leg_poles
from .optimise import PairProblem, PairSolution, padded_frames, solve
from .placement import (
    centred_placement,
    hull_points,
    initial_placement,
    resting_frames,
    standing_ups,
    upright_pose,
)


@dataclass
class RetargetItem:
    """One work item: a source sequence and the object that replaces its own."""

    source: SequenceRecord
    source_object: PreparedObject
    target_object: PreparedObject
    correspondence: CorrespondenceResult  # source samples -> target samples
    correspondence_model_id: str | None = None
    key: str | None = None  # the work item's content key (flows); derived when None
    # objects of two categories: the correspondence to try when this one is degenerate (None: the
    # fit not held upright, without category models)
    fallback: Callable[[], CorrespondenceResult] | None = None


@dataclass
class RetargetResult:
    """The augmented row (accepted or not) and how it was made."""

    record: SequenceRecord
    solution: PairSolution | None  # None when the item was rejected before optimising
    source_metrics: dict[str, float | None]
    contacts: int  # source contact (frame, joint) entries
    seconds: float = 0.0
    reasons: list[str] = field(default_factory=list)

    @property
    def accepted(self) -> bool:
        return self.record.quality.accepted


def correspondence_for(model_source: Canonicaliser | None, model_target: Canonicaliser | None,
                       source: PreparedObject, target: PreparedObject, upright: bool = True) -> CorrespondenceResult:
    """Dense correspondence of the source's samples onto the target's. Each object is
    canonicalised by its own category's model (None: the sign-fixed PCA frame); the refinement then
    settles the remaining discrete ambiguity. Objects of two categories are fitted as partial
    shapes (trimmed fits); ``upright``, in their mesh frames turned about +y only, the library's up
    (their canonical frames need not meet, and a free rigid fit of a stool to a chair can put the
    stool's seat on the chair's back); else from every cube rotation of their canonical frames."""
    s, t = cloud_of(source), cloud_of(target)
    return correspond(model_source, s.points, s.normals, t.points, t.normals, target_model=model_target,
                      partial=source.category != target.category, upright=upright)


def pair_item(source: SequenceRecord, source_object: PreparedObject, target_object: PreparedObject,
              model_source: Canonicaliser | None, model_target: Canonicaliser | None,
              model_id: str | None = None, key: str | None = None) -> RetargetItem:
    """The work item of a (sequence, target object) pair: its correspondence
    (:func:`correspondence_for`) and, across categories, the fit not held upright as the fallback
    :func:`retarget` tries when the upright one is degenerate (computed only then)."""
    corr = correspondence_for(model_source, model_target, source_object, target_object)
    fallback = None
    if source_object.category != target_object.category:
        def fallback() -> CorrespondenceResult:
            return correspondence_for(model_source, model_target, source_object, target_object, upright=False)
    return RetargetItem(source, source_object, target_object, corr, model_id, key=key, fallback=fallback)


def augmented_id(item: RetargetItem, config: RetargetConfig) -> str:
    """``aug-`` + 16 hex digits: the item key, or (source sequence, target object, settings, code)."""
    key = item.key or json.dumps([item.source.sequence_id, item.target_object.object_id,
                                  item.correspondence_model_id, config.content_hash(), code_version()])
    return "aug-" + hashlib.sha256(key.encode()).hexdigest()[:16]


def farthest_points(points: np.ndarray, k: int) -> np.ndarray:
    """k points (k, 3) of ``points`` (P, 3) spread by farthest-point sampling from the first."""
    p = np.asarray(points, dtype=np.float64)
    k = min(k, len(p))
    chosen = [0]
    d = np.linalg.norm(p - p[0], axis=1)
    for _ in range(k - 1):
        i = int(np.argmax(d))
        chosen.append(i)
        d = np.minimum(d, np.linalg.norm(p - p[i], axis=1))
    return p[chosen]


def capsule_depths(points: np.ndarray, joints: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Deepest penetration (T, K) of any of ``points`` (T, P, 3) into each capsule, metres (0 when
    none is inside). joints (T, 52, 3), radii (K,)."""
    a, b = joints[:, CAPSULE_JOINTS[:, 0]], joints[:, CAPSULE_JOINTS[:, 1]]
    centre = points.mean(1)
    reach = np.linalg.norm(points - centre[:, None], axis=-1).max(1)
    near = segment_distance(centre[:, None], a, b) < reach[:, None] + radii
    out = np.zeros(a.shape[:2])
    for k in np.flatnonzero(near.any(0)):
        t = np.flatnonzero(near[:, k])
        d = segment_distance(points[t], a[t, k][:, None], b[t, k][:, None]) - radii[k]
        out[t, k] = np.maximum(-d.min(1), 0.0)
    return out


def _joint_radii(radii: np.ndarray) -> np.ndarray:
    """Per joint, the smallest radius of the capsules it ends: how far out it must stay. (52,)"""
    r = np.full(NUM_JOINTS, np.inf)
    for k, (a, b) in enumerate(CAPSULE_JOINTS):
        r[a] = min(r[a], radii[k])
        r[b] = min(r[b], radii[k])
    return np.where(np.isfinite(r), r, 0.0)


def build_problem(item: RetargetItem, contacts: SourceContacts, src_query: MeshQuery, tgt_query: MeshQuery,
                  config: RetargetConfig, min_tipping: float = metrics.TIPPING_ANGLE
                  ) -> tuple[PairProblem | None, str | None]:
    """The optimisation problem of one item, or (None, reason) when its correspondence is degenerate.
    ``min_tipping`` (degrees): which stable poses count as ones to set an object down in
    (``quality.min_tipping_angle``)."""
    src, so, to = item.source, item.source_object, item.target_object
    S = np.asarray(src.joints, dtype=np.float64)
    R_s, t_s = np.asarray(src.obj_R, float), np.asarray(src.obj_t, float)
    mapped = map_points(contacts.points, so, to, item.correspondence, tgt_query)
    why = degenerate_reason(contacts, mapped, so, to, config.min_mapped_spread, config.min_confidence)
    if why is not None:
        return None, why
    R0, t0, rest_up = initial_placement(R_s, t_s, so, to, item.correspondence.rotation, contacts, mapped,
                                        min_tipping=min_tipping)
    radii = capsule_radii(S)
    cmask = contacts.mask()
    mids = (S[:, CAPSULE_JOINTS[:, 0]] + S[:, CAPSULE_JOINTS[:, 1]]) / 2
    d_mid = src_query.signed_distance(to_object_frame(mids, R_s, t_s)).astype(np.float64)
    excluded = cmask[:, CAPSULE_JOINTS].any(-1)  # (T, K)
    joint_margin = np.minimum(_joint_radii(radii)[None], np.maximum(contacts.distances, 0.0))
    joint_margin[cmask] = 0.0
    mid_margin = np.minimum(radii[None], np.maximum(d_mid, 0.0))
    mid_margin[excluded] = 0.0
    hand = np.zeros(NUM_JOINTS, dtype=bool)
    hand[[20, 21, *HAND_JOINTS]] = True
    near = hand[None] & ~cmask & (contacts.distances < config.near_distance)
    clear = hand[None] & ~cmask & ~near
    src_pts = farthest_points(so.surface_points, config.object_points)
    allowance = capsule_depths(np.einsum("tij,pj->tpi", R_s, src_pts) + t_s[:, None], S, radii)
    rest, rest_h = resting_frames(so, R_s, t_s)
    untouched = rest & ~cmask.any(1) & ~(contacts.distances[:, hand] < metrics.HOLD_DISTANCE).any(1)
    return PairProblem(
        source_joints=S, init_R=R0, init_t=t0,
        contact_frames=contacts.frames, contact_joints=contacts.joints,
        contact_points=mapped.points, contact_normals=mapped.normals,
        contact_offsets=contact_offsets(to_object_frame(S, R_s, t_s)[contacts.frames, contacts.joints], contacts,
                                        mapped, item.correspondence.rotation),
        contact_source_normals=np.einsum("cij,cj->ci", R_s[contacts.frames], contacts.normals),
        near_mask=near, near_distance=np.where(near, contacts.distances, 0.0), clear_mask=clear,
        proxy_margin=np.concatenate([joint_margin, mid_margin], 1), capsule_excluded=excluded,
        capsule_allowance=allowance, radii=radii,
        sdf_grid=to.sdf_grid, sdf_lo=to.sdf_min, sdf_hi=to.sdf_max,
        object_points=farthest_points(to.surface_points, config.object_points),
        hull=hull_points(to.vertices), rest=rest, rest_height=np.where(rest, rest_h, 0.0), rest_up=rest_up,
        untouched=untouched,
        poles=leg_poles(S),
    ), None


def motion_metrics(joints: np.ndarray, obj_R: np.ndarray, obj_t: np.ndarray, obj: PreparedObject,
                   query: MeshQuery, fps: float, reference: SourceContacts | None = None,
                   expected_up: np.ndarray | None = None, quality: QualitySpec | None = None
                   ) -> tuple[dict, np.ndarray]:
    """Quality metrics of a motion with its object, and the (T, 52) joint distances they came from.

    ``reference`` (the source's contacts) adds the contact metrics of an augmented motion against
    its source: CH_prec / CH_rec / CH_F1 and the contact-distance error; ``expected_up`` (T, 3),
    the resting pose the source's carries over to (:func:`expected_rest_up`), judged as
    ``quality.rest_pose`` says (default: :class:`QualitySpec`'s)."""
    q = quality or QualitySpec()
    dist = joint_object_distances(query, joints, obj_R, obj_t).astype(np.float64)
    out: dict[str, float | None] = {**metrics.motion_quality(dist, joints, obj.vertices, obj_R, obj_t, fps, obj,
                                                             expected_up, q.rest_pose, q.min_tipping_angle),
                                    "ch_prec": None, "ch_rec": None, "ch_f1": None, "contact_distance_error": None}
    if reference is not None:
        p, r, f = metrics.hand_contact_prf(reference.distances, dist)
        out.update(ch_prec=p, ch_rec=r, ch_f1=f,
                   contact_distance_error=metrics.contact_distance_error(reference.distances, dist, reference.mask()))
    return out, dist


def expected_rest_up(item: RetargetItem, min_tipping: float = metrics.TIPPING_ANGLE) -> np.ndarray:
    """(T, 3): in the frames where the source object rests on the ground, the up direction the
    target should have in its own frame -- the pose the placement sets it down in
    (:func:`.placement.rest_pose_choice`): the source's up carried by the correspondence's
    rotation Q (source frame -> target frame), or, across categories, upright where the source
    stands upright and the target can; NaN elsewhere."""
    src = item.source
    rest, _ = resting_frames(item.source_object, src.obj_R, src.obj_t)
    src_up = np.asarray(src.obj_R, dtype=np.float64)[:, 1, :]
    up = src_up @ np.asarray(item.correspondence.rotation, float).T
    standing = standing_ups(item.target_object, min_tipping)
    k = upright_pose(standing) if item.source_object.category != item.target_object.category else None
    if k is not None:
        upright = np.degrees(np.arccos(np.clip(src_up[:, 1], -1.0, 1.0))) <= metrics.REST_ANGLE
        up[upright] = standing[k]
    up[~rest] = np.nan
    return up


def _record(item: RetargetItem, config: RetargetConfig, joints: np.ndarray, obj_R: np.ndarray, obj_t: np.ndarray,
            dist: np.ndarray, quality: Quality, recipe_hash: str | None) -> SequenceRecord:
    src, to = item.source, item.target_object
    return measured_record(
        sequence_id=augmented_id(item, config), source_sequence_id=src.sequence_id, dataset=src.dataset,
        split=src.split, texts=src.texts, fps=src.fps, joints=joints.astype(np.float32),
        hand_rot=hand_rotation_scalars(joints).astype(np.float32), obj_R=obj_R, obj_t=obj_t, obj=to,
        distances=dist, quality=quality, contact_threshold=config.contact_threshold,
        provenance=Provenance("augmented", source_object_id=item.source_object.object_id,
                              target_object_id=to.object_id, correspondence_model_id=item.correspondence_model_id,
                              recipe_hash=recipe_hash, code_version=code_version()),
        betas=src.betas, gender=src.gender)


def _check_item(i: int, item: RetargetItem) -> None:
    src = item.source
    T = src.num_frames
    for name, arr, shape in (("joints", src.joints, (T, 52, 3)), ("obj_R", src.obj_R, (T, 3, 3)),
                             ("obj_t", src.obj_t, (T, 3))):
        if np.shape(arr) != shape:
            raise ValueError(f"items[{i}].source.{name}: expected shape {shape}, got {np.shape(arr)}")
        if not np.isfinite(arr).all():
            raise ValueError(f"items[{i}].source.{name}: contains NaN or inf")
    if T < 2:
        raise ValueError(f"items[{i}].source: needs at least 2 frames, got {T}")
    if src.object_id != item.source_object.object_id:
        raise ValueError(f"items[{i}].source_object: is {item.source_object.object_id}, the sequence "
                         f"uses {src.object_id}")


def retarget(items: list[RetargetItem], config: RetargetConfig = RetargetConfig(),
             quality: QualitySpec = QualitySpec(), recipe_hash: str | None = None,
             queries: dict[str, MeshQuery] | None = None, inject_lr: float | None = None,
             on_result: Callable[[int, RetargetResult], None] | None = None) -> list[RetargetResult]:
    """Retarget every item; one result per item, in order, accepted or rejected with its reasons.

    Items are optimised up to ``config.batch_size`` at a time, each batch holding items of one
    frame bucket (:func:`~.optimise.padded_frames`, in the order they come): a result is then the
    same bits whatever the batch size and whichever items share its batch. ``on_result(i, result)``
    is called as each item's result is made (a caller can keep it at once); ``queries`` caches a
    :class:`~pipeline.contacts.MeshQuery` per object id across calls. An item of two categories
    whose correspondence is degenerate is tried once more with its ``fallback`` correspondence
    (when it has none, :func:`correspondence_for` not held upright, without models) before it is
    rejected."""
    for i, it in enumerate(items):
        _check_item(i, it)
    items = list(items)  # an item whose correspondence falls back is replaced here, not in the caller's list
    queries = {} if queries is None else queries

    def q(obj: PreparedObject) -> MeshQuery:
        if obj.object_id not in queries:
            queries[obj.object_id] = MeshQuery(*obj.solid)
        return queries[obj.object_id]

    results: list[RetargetResult | None] = [None] * len(items)
    # the problems waiting for their batch, per frame bucket (dicts keep the buckets' first-seen order)
    pending: dict[int, list[tuple[int, PairProblem, SourceContacts, dict, float]]] = {}

    def done(i: int, result: RetargetResult) -> None:
        results[i] = result
        if on_result is not None:
            on_result(i, result)

    def flush(bucket: int) -> None:
        batch = pending.pop(bucket)
        t0 = time.perf_counter()
        sols = solve([p for _, p, _, _, _ in batch], config, inject_lr)
        share = (time.perf_counter() - t0) / len(batch)
        for (i, _, contacts, src_metrics, prep_s), sol in zip(batch, sols):
            t1 = time.perf_counter()
            res = _finish(items[i], sol, contacts, src_metrics, config, quality, recipe_hash, q(items[i].target_object))
            res.seconds = prep_s + share + time.perf_counter() - t1
            done(i, res)

    for i, item in enumerate(items):
        t0 = time.perf_counter()
        src = item.source
        sq, tq = q(item.source_object), q(item.target_object)
        contacts = source_contacts(src.joints, src.obj_R, src.obj_t, sq, config.contact_threshold)
        src_metrics = dict(src.quality.metrics)
        if src_metrics.get("penetration") is None or src_metrics.get("body_penetration") is None:
            src_metrics, _ = motion_metrics(np.asarray(src.joints, float), src.obj_R, src.obj_t,
                                            item.source_object, sq, src.fps)
        problem, why = build_problem(item, contacts, sq, tq, config, quality.min_tipping_angle)
        if problem is None and item.source_object.category != item.target_object.category:
            # the upright fit left the contacts without a counterpart: the free fit, when it has one
            corr = item.fallback() if item.fallback is not None else \
                correspondence_for(None, None, item.source_object, item.target_object, upright=False)
            alt = dataclasses.replace(item, correspondence=corr, fallback=None)
            alt_problem, _ = build_problem(alt, contacts, sq, tq, config, quality.min_tipping_angle)
            if alt_problem is not None:
                item, problem, why = alt, alt_problem, None
                items[i] = alt
        if problem is None:
            res = _rejected_early(item, contacts, src_metrics, config, quality, recipe_hash, tq, why)
            res.seconds = time.perf_counter() - t0
            done(i, res)
            continue
        bucket = padded_frames(problem.num_frames)
        pending.setdefault(bucket, []).append((i, problem, contacts, src_metrics, time.perf_counter() - t0))
        if len(pending[bucket]) >= config.batch_size:
            flush(bucket)
    for bucket in list(pending):
        flush(bucket)
    return results  # type: ignore[return-value]


def _finish(item, sol: PairSolution, contacts, src_metrics, config, quality, recipe_hash, tq) -> RetargetResult:
    J = sol.joints
    m, dist = motion_metrics(J, sol.obj_R, sol.obj_t, item.target_object, tq, item.source.fps, contacts,
                             expected_rest_up(item, quality.min_tipping_angle), quality)
    reasons = [sol.diverged] if sol.diverged else []
    if quality.max_tilt < 90.0:  # the y-up-only check, when a recipe asks for it; not a stored column
        m["tilt"] = metrics.tilt_degrees(item.source.obj_R, sol.obj_R)
    reasons += gate_reasons(m, src_metrics, quality)
    q = Quality(m, accepted=not reasons, reject_reason="; ".join(reasons) or None)
    rec = _record(item, config, J, sol.obj_R, sol.obj_t, dist, q, recipe_hash)
    return RetargetResult(rec, sol, src_metrics, contacts.count, reasons=reasons)


def _rejected_early(item, contacts, src_metrics, config, quality, recipe_hash, tq, why: str) -> RetargetResult:
    """An item that is not optimised (degenerate correspondence): kept, with the target placed in
    the source pose by the ground rule, measured, and rejected with the reason."""
    src = item.source
    R0, t0, _ = centred_placement(src.obj_R, src.obj_t, item.source_object, item.target_object,
                                  item.correspondence.rotation, quality.min_tipping_angle)
    J = np.asarray(src.joints, dtype=np.float64)
    m, dist = motion_metrics(J, R0, t0, item.target_object, tq, src.fps, contacts,
                             expected_rest_up(item, quality.min_tipping_angle), quality)
    q = Quality(m, accepted=False, reject_reason=why)
    return RetargetResult(_record(item, config, J, R0, t0, dist, q, recipe_hash), None, src_metrics,
                          contacts.count, reasons=[why])
