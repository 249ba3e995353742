"""The training loss (FACTS §5, paper appendix A.1), on normalised frames (N, L, 195) and their
denormalised joints and object pose; see :mod:`light_model.train` for the two weightings and the
reductions.

- :func:`masked_mse`: the denoising term over a feature slice and the real frames;
- :func:`velocity_error`: L_fs (feet in ground-truth contact) and L_v (all joints, the object's
  translation and 6D rotation), the squared difference of predicted and true frame differences;
- :func:`contact_error`: L_cont, the squared distance of joints in ground-truth contact to the
  object's surface points placed by the true pose;
- :func:`bone_error`: L_bone (``loss.bone``, off by default; not in the paper), the squared
  difference of predicted and true bone lengths;
- :func:`offset_error`: L_off (``loss.offsets``, off by default; not in the paper), the squared
  difference of predicted and true bone vectors (each joint's offset from its parent), each
  coordinate scaled by its spread in the data: the joints' structure weighed as a model of
  ``data.joints: offsets`` weighs it, while the model still gives positions;
- :func:`penetration_error`: L_pen (``loss.pen``, off by default; not in the paper), the squared
  depth by which the object's surface points lie deeper inside the body's capsules than they do in
  the truth: the body kept out of the object as far as the data keeps it out (zero at the truth,
  so the data's own contacts are not pushed apart); the object placed by its true pose
  (``loss.pen_pose: truth``, as L_cont places it) or by the predicted one (``predicted``: the
  object's pose, the least certain of the predictions, then moves away from the body);
- :func:`denoising_weight`: the per-feature weight that makes the x0 error the MSE of what the
  heads predict (x0 or v);
- :func:`losses`: the weighted sum and its parts.

Shapes: N batch, L window frames, M tokens per frame, 195 frame width, P object points.
"""

from __future__ import annotations

import torch

from light_model.config import LossConfig
from light_model.data import Normaliser
from light_model.frame import BODY, FRAME, HAND, JOINTS, OBJ_ROT6D, OBJ_TRANS, OBJECT, feature_levels
from light_model.schedule import NoiseSchedule
from pipeline.body import BODY_CAPSULES, capsule_depths_torch, capsule_radii_torch
from pipeline.rotation import rot6d_to_matrix_torch
from pipeline.skeleton import BONES, FOOT_JOINTS, bone_vectors

# L_pen's sample of each window, drawn per step: every capsule against every point costs
# N x L / PEN_STRIDE x PEN_POINTS x 20 distances (64 windows of 120 frames: 1.2 M, forward and
# backward 0.065 s on 2 cores, measured; 64 points every 2nd frame: 0.68 s)
PEN_POINTS = 32  # object surface points, at random from the window's
PEN_STRIDE = 4  # every PEN_STRIDE-th frame, from a random one of the first PEN_STRIDE


def masked_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, cols: slice,
               weight: torch.Tensor | None = None) -> torch.Tensor:
    """Mean of weight * (pred - target)^2 over the real frames (mask (N, L)) and the columns
    ``cols`` of (N, L, 195) frames; ``weight`` (N, L, 195), default 1."""
    sq = (pred[..., cols] - target[..., cols]).pow(2)
    err = (sq if weight is None else sq * weight[..., cols]).sum(-1)  # (N, L)
    width = len(range(FRAME)[cols])
    return (err * mask).sum() / (mask.sum() * width).clamp_min(1)


def velocity_error(pred: torch.Tensor, target: torch.Tensor, pair_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per sample: the sum over t >= 1 and the item axes of ||(p_t - p_{t-1}) - (g_t - g_{t-1})||^2
    weighted by pair_mask, and the number of terms (the mask's sum). pred, target (N, L, ..., C);
    pair_mask (N, L - 1, ...) 0/1 weight of each (t - 1, t) pair and item. Returns ((N,), (N,))."""
    d = (pred[:, 1:] - pred[:, :-1]) - (target[:, 1:] - target[:, :-1])
    e = d.pow(2).sum(-1) * pair_mask
    return e.reshape(len(e), -1).sum(1), pair_mask.reshape(len(e), -1).sum(1)


def contact_error(joints: torch.Tensor, contacts: torch.Tensor, obj_R: torch.Tensor, obj_t: torch.Tensor,
                  points: torch.Tensor) -> torch.Tensor:
    """Per sample: sum over the (frame, joint) pairs in contact of the squared distance from the
    joint to the nearest object surface point, the points placed by the object's pose.
    joints (N, L, 52, 3) metres; contacts (N, L, 52) bool (real frames only); obj_R (N, L, 3, 3),
    obj_t (N, L, 3) the object pose; points (N, P, 3) in the object's frame. Returns the sums (N,)
    and the numbers of terms (N,)."""
    out = joints.new_zeros(len(joints))
    count = contacts.reshape(len(contacts), -1).sum(1).to(joints.dtype)
    for n in range(len(joints)):
        t, j = torch.nonzero(contacts[n], as_tuple=True)
        if len(t) == 0:
            continue
        local = ((joints[n, t, j] - obj_t[n, t])[:, None, :] @ obj_R[n, t]).squeeze(1)  # R^T (p - t), (K, 3)
        d = torch.cdist(local, points[n]).amin(1)  # (K,)
        out[n] = d.pow(2).sum()
    return out, count


def losses(pred: torch.Tensor, x0: torch.Tensor, batch: dict, normaliser: Normaliser, config: LossConfig,
           weight: torch.Tensor | None = None, offset_spread: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """The training loss and its parts. pred, x0 (N, L, 195) normalised frames (prediction and
    truth); batch: ``mask`` (N, L), ``contacts`` (N, L, 52), ``foot_contacts`` (N, L, 4),
    ``object_points`` (N, P, 3); ``weight`` (N, L, 195) of each feature's squared x0 error in the
    denoising terms (``denoising_weight``; default 1); ``offset_spread`` (51, 3), metres, the
    spread of each bone vector's coordinates in the data, in :data:`BONES`' order (needed when
    ``config.offsets`` > 0). Returns ``loss`` and the parts: body, hand, object (weighted masked
    MSEs, normalised units), x0 (the unweighted masked MSE over all features), fs, v, cont, bone
    (metres², reduced as ``config.reduction`` says), offsets (normalised units, so reduced) and
    pen (metres², reduced; only when ``config.pen`` > 0)."""
    mask = batch["mask"].to(pred.dtype)
    parts = {"body": masked_mse(pred, x0, mask, BODY, weight), "hand": masked_mse(pred, x0, mask, HAND, weight),
             "object": masked_mse(pred, x0, mask, OBJECT, weight), "x0": masked_mse(pred, x0, mask, slice(0, FRAME))}
    denoise = parts["x0"] if weight is None else masked_mse(pred, x0, mask, slice(0, FRAME), weight)
    p, g = normaliser.denormalise(pred.float()), normaliser.denormalise(x0.float())
    N, L = p.shape[:2]
    pj, gj = p[..., JOINTS].reshape(N, L, 52, 3), g[..., JOINTS].reshape(N, L, 52, 3)
    pair = mask[:, 1:] * mask[:, :-1]  # (N, L - 1)
    feet = FOOT_JOINTS.tolist()
    c = config

    def reduce(*terms: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        if c.reduction == "sum":
            return sum(t for t, _ in terms).mean()
        return sum(t.sum() / n.sum().clamp_min(1) for t, n in terms)

    fs = velocity_error(pj[:, :, feet], gj[:, :, feet], pair[..., None] * batch["foot_contacts"][:, 1:].to(pair))
    v = (velocity_error(pj, gj, pair[..., None].expand(N, L - 1, 52)),
         velocity_error(p[..., OBJ_TRANS], g[..., OBJ_TRANS], pair), velocity_error(p[..., OBJ_ROT6D], g[..., OBJ_ROT6D], pair))
    contacts = batch["contacts"] & batch["mask"][..., None]
    R_g, t_g = rot6d_to_matrix_torch(g[..., OBJ_ROT6D]), g[..., OBJ_TRANS]  # the true object pose (L_cont, L_pen)
    cont = contact_error(pj, contacts, R_g, t_g, batch["object_points"].float())
    parts.update(fs=reduce(fs), v=reduce(*v), cont=reduce(cont))
    if c.weighting == "paper":
        loss = denoise + c.fs * parts["fs"] + c.v * parts["v"] + c.cont * parts["cont"]
    else:
        loss = (parts["body"] + parts["hand"] + 0.6 * parts["object"] + 0.3 * parts["cont"] + 0.8 * parts["fs"] / 2) / 1.6
    if c.bone > 0:  # only when asked: a length's gradient is undefined where two joints meet
        parts["bone"] = reduce(bone_error(pj, gj, mask))
        loss = loss + c.bone * parts["bone"]
    if c.offsets > 0:
        if offset_spread is None or tuple(offset_spread.shape) != (51, 3):
            raise ValueError("offset_spread: loss.offsets > 0 needs the bone vectors' spread, (51, 3) "
                             f"metres; got {None if offset_spread is None else tuple(offset_spread.shape)}")
        parts["offsets"] = reduce(offset_error(pj, gj, mask, offset_spread.to(pj)))
        loss = loss + c.offsets * parts["offsets"]
    if c.pen > 0:
        R_p, t_p = (R_g, t_g) if c.pen_pose == "truth" else (rot6d_to_matrix_torch(p[..., OBJ_ROT6D]), p[..., OBJ_TRANS])
        P = batch["object_points"].shape[1]  # a random subset of the points, from a random frame on (torch's
        pick = torch.randperm(P, device=pj.device)[:PEN_POINTS]  # generator: train_step seeds it per step)
        first = int(torch.randint(0, PEN_STRIDE, ()))
        parts["pen"] = reduce(penetration_error(pj, R_p, t_p, gj, R_g, t_g,
                                                batch["object_points"][:, pick].float(), mask,
                                                slice(first, None, PEN_STRIDE)))
        loss = loss + c.pen * parts["pen"]
    return {"loss": loss, **parts}


def penetration_error(joints: torch.Tensor, obj_R: torch.Tensor, obj_t: torch.Tensor, true_joints: torch.Tensor,
                      true_R: torch.Tensor, true_t: torch.Tensor, points: torch.Tensor, mask: torch.Tensor,
                      frames: slice = slice(None)) -> tuple[torch.Tensor, torch.Tensor]:
    """Per sample: the sum over the real frames (mask (N, L)) that ``frames`` takes and the object
    points of relu(depth - true depth)^2, depth how deep the point, placed by the object's pose,
    lies inside the body's capsules without the hands (:data:`pipeline.body.BODY_CAPSULES`, radii
    from the true skeleton's real frames), and the number of terms. joints, true_joints
    (N, L, 52, 3) metres; obj_R, true_R (N, L, 3, 3); obj_t, true_t (N, L, 3) the prediction's and
    the truth's poses; points (N, P, 3) in the object's frame. Returns ((N,), (N,))."""
    m = mask[:, frames].to(joints.dtype)
    pts = points[:, None]  # (N, 1, P, 3)
    radii = capsule_radii_torch(true_joints, mask)

    def depth(J, R, t):  # (N, L', P): the points posed by R, t against the body of J
        world = pts @ R[:, frames].transpose(-1, -2) + t[:, frames, None]
        return capsule_depths_torch(world, J[:, frames], radii[:, None], BODY_CAPSULES)

    with torch.no_grad():
        truth = depth(true_joints, true_R, true_t)
    e = (depth(joints, obj_R, obj_t) - truth).clamp_min(0).pow(2).sum(-1) * m
    return e.sum(1), m.sum(1) * points.shape[1]


def offset_error(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
                 spread: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per sample: the sum over real frames (mask (N, L)), the 51 bones and their 3 coordinates of
    ((o_pred - o_true) / spread)^2, o_j = p_j - p_parent(j) the bone vector; pred, target
    (N, L, 52, 3) joints in metres, spread (51, 3) metres. Returns ((N,), (N,)): the sum and the
    number of terms."""
    e = ((bone_vectors(pred) - bone_vectors(target)) / spread).pow(2).sum((-1, -2)) * mask
    return e.sum(1), mask.sum(1) * spread.numel()


def bone_error(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per sample: the sum over real frames (mask (N, L)) and the 51 bones of (|p_j - p_parent| -
    |g_j - g_parent|)^2, and the number of terms. pred, target (N, L, 52, 3) joints in metres.
    Returns ((N,), (N,))."""
    length = lambda j: (bone_vectors(j).pow(2).sum(-1) + 1e-12).sqrt()  # noqa: E731  (N, L, 51)
    e = (length(pred) - length(target)).pow(2) * mask[..., None]
    return e.reshape(len(e), -1).sum(1), mask.sum(1) * len(BONES)


def denoising_weight(prediction: str, schedule: NoiseSchedule, levels: torch.Tensor,
                     slices: tuple[tuple[int, int], ...], like: torch.Tensor, cap: float = 0.0) -> torch.Tensor | None:
    """The weight of each feature's squared x0 error (token levels (N, L, M) of the tokens
    ``slices`` -> (N, L, 195)) that makes the denoising loss the MSE of what the heads predict:
    None (1) for x0; 1 / (1 - abar) = 1 + SNR for v, since x0_pred - x0 = -sqrt(1 - abar)
    (v_pred - v), capped at ``cap`` when it is > 0."""
    if prediction == "x0":
        return None
    w = 1.0 / (1.0 - schedule.alpha_bar_at(feature_levels(levels, slices), like)).clamp_min(1e-12)
    return w.clamp_max(cap) if cap > 0 else w
