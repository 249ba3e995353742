"""The retargeting optimisation (FACTS §4, step 3), batched over (sequence, target) pairs in torch.

One problem per pair, all frames at once. Variables: the target's pose per frame (6D rotation and
translation) and the bounded human adjustments of :mod:`.kinematics`. Loss, each term averaged
over the pair's frames:

- ``con``: every source contact (frame, joint) -- the joint must sit where it sat relative to
  the source surface, relative to its mapped target point: its source offset turned onto the
  target's surface there (:func:`.contacts.contact_offsets`). This is the vector form of "the
  distance between each contact joint and its corresponding target point matches the source
  distance", which also keeps the side the joint approached from;
- ``near``: hand joints close to the source object but not touching it keep their source
  distance to the surface, and hand joints farther than ``near_distance`` stay at least that far
  from the target (so a hand reaches the target when it reached the source, no sooner: the
  frame-wise hand contacts stay those of the source, also when the target is larger);
- ``normal``: the target normal at each contact, in the world, points where the source normal did;
- ``colli``: the body proxy against the object (joints and capsule mid-points against the target's
  signed-distance grid, each kept at least as far out as in the source, up to its radius), and the
  object's surface points against the capsules (no deeper than the source object was in that
  capsule at that frame). Capsules that touch a contact joint are left to ``con``. The
  (frame, capsule) pairs tested are culled by distance and refreshed every few iterations;
- ``init``: the target pose stays near the initial trajectory; ``human``: the adjusted joints stay
  near the source;
- ``acc``: the changes to the motion (target pose minus initial, joints minus source) have small
  acceleration and velocity;
- ``ground``: no object point and no joint below the ground; ``support``: where the source object
  rests on the ground the target rests on it too; ``stable``: where the source is set down on a
  stable pose, the target keeps the stable pose its placement chose
  (:func:`.placement.settle_on_stable_poses`): its up direction's squared distance to that pose's;
  ``still``: where the source rests on the ground untouched (no joint in contact, no hand joint
  within ``metrics.HOLD_DISTANCE``) in two frames running, the target does not move between them
  (its translation's and its rotation's change, the rotation's times the object's radius): an object
  nobody touches stays where it is, whatever the hands reaching for it ask of ``near``;
  ``reach``: the legs are not over-stretched.

Pairs are padded to a whole number of ``FRAME_BUCKET`` frames (:func:`padded_frames`), alone or in
a batch, and a batch's pairs share that length: every pair's computation is then the same, bit
for bit, alone or next to any pairs of its bucket (tested), so batching pairs for speed (1.4x on 4
pairs here) leaves every result as it is.

Shapes: N pairs, T frames (``padded_frames`` of the longest), C contacts, K capsules, P object
points, H hull points, G the signed-distance grid's resolution.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from ..body import CAPSULE_JOINTS, segment_distance_torch
from ..lr_schedule import warmup_cosine
from ..rotation import matrix_to_rot6d, rot6d_to_matrix, rot6d_to_matrix_torch
from ..torch_threads import torch_threads
from .config import RetargetConfig
from .kinematics import Adjuster

TERMS = ("con", "near", "normal", "colli", "init", "human", "acc", "ground", "support", "stable", "still", "reach")
VELOCITY_FACTOR = 0.1  # weight of velocity against acceleration inside ``acc``
WARMUP = 10  # iterations of linear learning-rate warm-up
FRAME_BUCKET = 16  # pairs are padded to a multiple of this many frames


def padded_frames(frames: int) -> int:
    """The length a pair of ``frames`` frames is optimised at: the next multiple of
    ``FRAME_BUCKET`` (pairs of one bucket batch together without changing one another's bits)."""
    return -(-int(frames) // FRAME_BUCKET) * FRAME_BUCKET


@dataclass
class PairProblem:
    """Everything the optimiser needs for one pair, numpy, in metres."""

    source_joints: np.ndarray  # (T, 52, 3)
    init_R: np.ndarray  # (T, 3, 3) initial target pose
    init_t: np.ndarray  # (T, 3)
    contact_frames: np.ndarray  # (C,) int
    contact_joints: np.ndarray  # (C,) int
    contact_points: np.ndarray  # (C, 3) mapped target points, target mesh frame
    contact_normals: np.ndarray  # (C, 3) target normals there, target mesh frame
    contact_offsets: np.ndarray  # (C, 3) where the joint sits relative to its target point, target frame
    contact_source_normals: np.ndarray  # (C, 3) source normals at the contacts, world
    near_mask: np.ndarray  # (T, 52) bool: hand joint near the source object, not in contact
    near_distance: np.ndarray  # (T, 52) its source distance
    clear_mask: np.ndarray  # (T, 52) bool: hand joint farther than the near distance from the source object
    proxy_margin: np.ndarray  # (T, 52 + K) least distance of joints and capsule mid-points to the target
    capsule_excluded: np.ndarray  # (T, K) bool: capsule touches a contact joint
    capsule_allowance: np.ndarray  # (T, K) depth the source object reached into each capsule
    radii: np.ndarray  # (K,)
    sdf_grid: np.ndarray  # (G, G, G) target signed distances, C order over (x, y, z)
    sdf_lo: np.ndarray  # (3,)
    sdf_hi: np.ndarray  # (3,)
    object_points: np.ndarray  # (P, 3) target surface points, mesh frame
    hull: np.ndarray  # (H, 3) target convex-hull vertices, mesh frame
    rest: np.ndarray  # (T,) bool: the source object rests on the ground
    rest_height: np.ndarray  # (T,) the source object's lowest height
    rest_up: np.ndarray  # (T, 3) object-frame up direction the target keeps where it is set down, NaN elsewhere
    untouched: np.ndarray  # (T,) bool: the source rests on the ground and nothing touches or holds it
    poles: np.ndarray  # (T, 2, 3) knee directions (kinematics.leg_poles)

    @property
    def num_frames(self) -> int:
        return len(self.source_joints)


@dataclass
class PairSolution:
    """The optimised motion of one pair and how the optimisation went."""

    joints: np.ndarray  # (T, 52, 3)
    obj_R: np.ndarray  # (T, 3, 3)
    obj_t: np.ndarray  # (T, 3)
    losses: dict[str, float] = field(default_factory=dict)  # unweighted terms at the end, and "total"
    initial_losses: dict[str, float] = field(default_factory=dict)
    iterations: int = 0
    converged: bool = False
    diverged: str | None = None  # why, when the optimisation diverged


def sdf_lookup(grid: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Trilinear signed distance from per-pair grids, differentiable in the points.

    grid (N, G, G, G) C order over (x, y, z); lo, hi (N, 3); points (N, M, 3) in each pair's mesh
    frame -> (N, M). Outside the grid: the value at the nearest grid point plus the distance to the
    grid box (as :func:`pipeline.objects.sample_sdf_grid`)."""
    N, M = points.shape[:2]
    lo3, hi3 = lo[:, None, :], hi[:, None, :]
    inside = torch.clamp(points, lo3, hi3)
    g = 2.0 * (inside - lo3) / (hi3 - lo3) - 1.0  # (N, M, 3) as (x, y, z)
    vol = grid.permute(0, 3, 2, 1)[:, None]  # (N, 1, z, y, x): grid_sample reads (x, y, z) as (W, H, D)
    val = F.grid_sample(vol, g.reshape(N, M, 1, 1, 3), mode="bilinear", padding_mode="border",
                        align_corners=True).reshape(N, M)
    return val + (points - inside).norm(dim=-1)


class _Batch:
    """The pairs of one batch as padded tensors."""

    def __init__(self, problems: list[PairProblem], dtype=torch.float32):
        self.N = len(problems)
        self.T = T = padded_frames(max(p.num_frames for p in problems))
        self.dtype = dtype
        lens = np.array([p.num_frames for p in problems])

        def pad(a: np.ndarray, fill_last: bool = True) -> np.ndarray:
            a = np.asarray(a)
            if len(a) == T:
                return a
            extra = np.repeat(a[-1:], T - len(a), 0) if fill_last else np.zeros((T - len(a),) + a.shape[1:], a.dtype)
            return np.concatenate([a, extra], 0)

        def stack(name: str, fill_last: bool = True, cast=dtype) -> torch.Tensor:
            arr = np.stack([pad(getattr(p, name), fill_last) for p in problems])
            return torch.as_tensor(arr, dtype=cast) if cast is not None else torch.as_tensor(arr)

        t = lambda a: torch.as_tensor(np.asarray(a), dtype=dtype)  # noqa: E731
        self.lengths = lens
        self.mask = torch.as_tensor(np.arange(T)[None] < lens[:, None], dtype=dtype)  # (N, T)
        self.frames = t(lens)  # (N,)
        self.S = stack("source_joints")
        self.poles = stack("poles")
        self.R0 = stack("init_R")
        self.t0 = stack("init_t")
        self.r6_0 = torch.as_tensor(matrix_to_rot6d(np.stack([pad(p.init_R) for p in problems])), dtype=dtype)
        self.margin = stack("proxy_margin")
        self.near = stack("near_mask", fill_last=False)
        self.near_d = stack("near_distance")
        self.clear = stack("clear_mask", fill_last=False)
        self.excluded = stack("capsule_excluded", cast=torch.bool)
        self.allow = stack("capsule_allowance")
        self.rest = stack("rest", fill_last=False, cast=torch.bool) & self.mask.bool()
        self.rest_h = stack("rest_height")
        rest_up = np.stack([pad(p.rest_up, fill_last=False) for p in problems])  # padding: zeros, masked
        self.stable = torch.as_tensor(np.isfinite(rest_up).all(-1), dtype=dtype) * self.mask  # (N, T)
        self.rest_up = torch.as_tensor(np.nan_to_num(rest_up), dtype=dtype)  # (N, T, 3)
        still = stack("untouched", fill_last=False, cast=torch.bool) & self.mask.bool()
        self.still = (still[:, 1:] & still[:, :-1]).to(dtype)  # (N, T - 1): both frames untouched
        self.radii = t(np.stack([p.radii for p in problems]))  # (N, K)
        self.grid = t(np.stack([p.sdf_grid for p in problems]))
        self.lo = t(np.stack([p.sdf_lo for p in problems]))
        self.hi = t(np.stack([p.sdf_hi for p in problems]))
        self.obj_pts = t(np.stack([p.object_points for p in problems]))  # (N, P, 3)
        hmax = max(len(p.hull) for p in problems)
        hull = np.stack([np.concatenate([p.hull, np.repeat(p.hull[:1], hmax - len(p.hull), 0)]) for p in problems])
        self.hull = t(hull)  # padded with a repeat of a real hull point: the minimum is unchanged
        centre = [(p.object_points.min(0) + p.object_points.max(0)) / 2 for p in problems]
        self.obj_centre = t(np.stack(centre))  # (N, 3)
        self.obj_radius = t([np.linalg.norm(p.object_points - c, axis=1).max() for p, c in zip(problems, centre)])
        # contacts, flattened over the batch
        self.cn = torch.as_tensor(np.concatenate([np.full(len(p.contact_frames), i) for i, p in enumerate(problems)]
                                                 ).astype(np.int64))
        def cat(name: str, width: int) -> np.ndarray:
            return np.concatenate([np.asarray(getattr(p, name), dtype=np.float64).reshape(len(p.contact_frames), width)
                                   for p in problems])

        self.ct = torch.as_tensor(cat("contact_frames", 1).ravel().astype(np.int64))
        self.cj = torch.as_tensor(cat("contact_joints", 1).ravel().astype(np.int64))
        self.cnrm = t(cat("contact_normals", 3))
        self.cq = t(cat("contact_points", 3)) + t(cat("contact_offsets", 3))  # where the joint sits, target frame
        self.csn = t(cat("contact_source_normals", 3))
        # rows of the (N * T)-flattened pose tensors and of the (N * T * 52)-flattened joints
        self.c_nt = self.cn * T + self.ct
        self.c_ntj = self.c_nt * 52 + self.cj
        self.ka = torch.as_tensor(CAPSULE_JOINTS[:, 0])
        self.kb = torch.as_tensor(CAPSULE_JOINTS[:, 1])


class _Objective:
    def __init__(self, b: _Batch, config: RetargetConfig):
        self.b = b
        self.cfg = config
        w = config.weights
        self.weights = {k: getattr(w, k) for k in TERMS}
        self.adjuster = Adjuster(b.S, b.poles, config.max_root_vertical, config.max_root_horizontal,
                                 config.max_arm_angle, config.max_finger_angle)
        self.cands: dict[str, torch.Tensor] | None = None

    def pose(self, v: dict[str, torch.Tensor]):
        R = rot6d_to_matrix_torch(v["r6"])  # (N, T, 3, 3)
        J, stretch = self.adjuster(v)
        return R, v["t"], J, stretch

    def refresh(self, v: dict[str, torch.Tensor]) -> None:
        """Choose the (pair, frame, capsule, object point) quadruples close enough to be tested:
        first (pair, frame, capsule) by the object's bounding sphere, then each point by its own
        distance to the capsule (within the capsule's radius plus ``colli_margin``)."""
        b = self.b
        with torch.no_grad():
            R, tr, J, _ = self.pose(v)
            c = (R @ b.obj_centre[:, None, :, None])[..., 0] + tr  # (N, T, 3)
            a, bb = J[:, :, b.ka], J[:, :, b.kb]  # (N, T, K, 3)
            d = segment_distance_torch(c[:, :, None], a, bb)  # (N, T, K)
            reach = b.radii[:, None, :] + self.cfg.colli_margin
            near = (d < b.obj_radius[:, None, None] + reach) & ~b.excluded & b.mask.bool()[..., None]
            n, t, k = torch.nonzero(near, as_tuple=True)
            keep = []
            for s in range(0, len(n), 4096):
                sl = slice(s, s + 4096)
                # (S, P, 3): each candidate's object points turned by its frame's rotation, one
                # product per candidate (not per point)
                pts = b.obj_pts[n[sl]] @ R[n[sl], t[sl]].transpose(-1, -2) + tr[n[sl], t[sl]][:, None]
                dd = segment_distance_torch(pts, a[n[sl], t[sl], k[sl]][:, None], bb[n[sl], t[sl], k[sl]][:, None])
                q, p = torch.nonzero(dd < reach[n[sl], 0, k[sl]][:, None], as_tuple=True)
                keep.append(torch.stack([n[sl][q], t[sl][q], k[sl][q], p]))
            if not keep or not sum(x.shape[1] for x in keep):
                self.cands = None
                return
            n, t, k, p = torch.cat(keep, 1)
            nt = n * b.T + t
            # what terms() reads, as rows of the flattened tensors, and the constants per candidate
            self.cands = {"n": n, "nt": nt, "ja": nt * 52 + b.ka[k], "jb": nt * 52 + b.kb[k],
                          "local": b.obj_pts[n, p], "radius": b.radii[n, k], "allow": b.allow[n, t, k]}

    def terms(self, v: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Unweighted terms, each (N,)."""
        b = self.b
        N, T = b.N, b.T
        m = b.mask
        R, tr, J, stretch = self.pose(v)
        Rf, trf, Jf = R.reshape(N * T, 3, 3), tr.reshape(N * T, 3), J.reshape(N * T * 52, 3)
        out = {}
        # contacts
        x = Jf.index_select(0, b.c_ntj)  # (C, 3)
        Rc = Rf.index_select(0, b.c_nt)  # (C, 3, 3)
        n_w = _turn(Rc, b.cnrm)
        q = _turn(Rc, b.cq) + trf.index_select(0, b.c_nt)
        zeros = torch.zeros(N, dtype=b.dtype)
        out["con"] = zeros.index_add(0, b.cn, ((x - q) ** 2).sum(-1)) / b.frames
        out["normal"] = zeros.index_add(0, b.cn, 1.0 - (n_w * b.csn).sum(-1)) / b.frames
        # body proxy points against the object's signed distance
        mids = (J[:, :, b.ka] + J[:, :, b.kb]) / 2
        proxy = torch.cat([J, mids], 2)  # (N, T, 52 + K, 3)
        d = proxy - tr[:, :, None]
        # R^T (x - t), one component at a time (a batched matmul costs a call per frame here)
        local = d[..., 0:1] * R[:, :, None, 0] + d[..., 1:2] * R[:, :, None, 1] + d[..., 2:3] * R[:, :, None, 2]
        M = proxy.shape[2]
        sdf = sdf_lookup(b.grid, b.lo, b.hi, local.reshape(N, T * M, 3)).reshape(N, T, M)
        colli = (torch.relu(b.margin - sdf) ** 2 * m[..., None]).sum((1, 2))
        hand_sdf = sdf[:, :, :52]
        out["near"] = (((hand_sdf - b.near_d) ** 2) * b.near
                       + torch.relu(self.cfg.near_distance - hand_sdf) ** 2 * b.clear).sum((1, 2)) / b.frames
        # object points against the capsules
        if self.cands is not None:
            c = self.cands
            pts = _turn(Rf.index_select(0, c["nt"]), c["local"]) + trf.index_select(0, c["nt"])  # (Q, 3)
            d = segment_distance_torch(pts, Jf.index_select(0, c["ja"]), Jf.index_select(0, c["jb"])) - c["radius"]
            pen = torch.relu(torch.relu(-d) - c["allow"]) ** 2
            colli = colli + zeros.index_add(0, c["n"], pen)
        out["colli"] = colli / b.frames
        # staying near the initial motion
        out["init"] = ((((tr - b.t0) ** 2).sum(-1) + 0.1 * ((v["r6"] - b.r6_0) ** 2).sum(-1)) * m).sum(1) / b.frames
        dJ = J - b.S
        out["human"] = (((dJ ** 2).sum((-1, -2))) * m).sum(1) / b.frames
        # smoothness of the changes
        dev = torch.cat([dJ.reshape(N, T, -1), tr - b.t0, v["r6"] - b.r6_0], -1)
        if T >= 3:
            m3 = m[:, 2:] * m[:, 1:-1] * m[:, :-2]
            acc = ((dev[:, 2:] - 2 * dev[:, 1:-1] + dev[:, :-2]) ** 2).sum(-1)
            vel = ((dev[:, 1:] - dev[:, :-1]) ** 2).sum(-1)
            out["acc"] = ((acc * m3).sum(1) + VELOCITY_FACTOR * (vel * m[:, 1:] * m[:, :-1]).sum(1)) / b.frames
        else:
            out["acc"] = zeros
        # ground and support
        # the height of each hull point, one component at a time: a matrix product's rounding
        # would depend on the batch's padded hull size, and so on the pair's batch partners
        h = b.hull[:, None]  # (N, 1, H, 3)
        up = R[:, :, 1, None, :]  # (N, T, 1, 3)
        low = (up[..., 0] * h[..., 0] + up[..., 1] * h[..., 1] + up[..., 2] * h[..., 2]).min(-1).values + tr[..., 1]
        below = torch.relu(-low) ** 2 + (torch.relu(-J[..., 1]) ** 2).sum(-1)
        out["ground"] = (below * m).sum(1) / b.frames
        out["support"] = (((low - b.rest_h) ** 2) * b.rest).sum(1) / b.frames
        out["stable"] = (((R[:, :, 1, :] - b.rest_up) ** 2).sum(-1) * b.stable).sum(1) / b.frames
        moved = ((tr[:, 1:] - tr[:, :-1]) ** 2).sum(-1) \
            + ((R[:, 1:] - R[:, :-1]) ** 2).sum((-1, -2)) * b.obj_radius[:, None] ** 2
        out["still"] = (moved * b.still).sum(1) / b.frames
        out["reach"] = ((stretch ** 2).sum(-1) * m).sum(1) / b.frames
        return out

    def total(self, terms: dict[str, torch.Tensor]) -> torch.Tensor:
        return sum(self.weights[k] * terms[k] for k in TERMS)


def _turn(R: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """R (..., 3, 3) applied to v (..., 3), broadcasting: a multiply and a sum (one matrix per
    vector; as fast as a batched matmul of 3x1 columns, without the reshapes)."""
    return (R * v[..., None, :]).sum(-1)


def solve(problems: list[PairProblem], config: RetargetConfig = RetargetConfig(),
          inject_lr: float | None = None) -> list[PairSolution]:
    """Optimise a batch of pairs together; returns one :class:`PairSolution` per problem, in order.
    A pair's solution is the same bits in any batch whose pairs share its :func:`padded_frames`
    (a batch of pairs of several lengths is padded to its longest: each pair's result then moves
    by rounding, well under a centimetre).

    A pair whose loss becomes non-finite or grows past ``config.divergence_factor`` times its
    initial value (or times 1, when it started below 1) is stopped, restored to its initial trajectory and reported as diverged; the
    others go on. ``inject_lr`` overrides the learning rate (tests use it to force divergence)."""
    if not problems:
        return []
    with torch_threads(config.threads):
        return _solve(problems, config, inject_lr)


def _solve(problems: list[PairProblem], config: RetargetConfig, inject_lr: float | None) -> list[PairSolution]:
    b = _Batch(problems)
    obj = _Objective(b, config)
    v = obj.adjuster.parameters(b.N, b.T)
    v["r6"] = b.r6_0.clone()
    v["t"] = b.t0.clone()
    for x in v.values():
        x.requires_grad_(True)
    lr = config.lr if inject_lr is None else inject_lr
    groups = [{"params": [v["t"]], "lr": 0.25 * lr}, {"params": [v["r6"]], "lr": 0.5 * lr},
              {"params": [v["root"], v["arm"], v["finger"]], "lr": lr}]
    opt = torch.optim.Adam(groups)
    base = [g["lr"] for g in opt.param_groups]
    alive = torch.ones(b.N, dtype=torch.bool)  # still optimised (not converged, not diverged)
    diverged: list[str | None] = [None] * b.N
    done_at = [config.iterations] * b.N
    converged = [False] * b.N
    history: list[torch.Tensor] = []
    obj.refresh(v)
    with torch.no_grad():
        first = obj.terms(v)
        first_total = obj.total(first)
    for it in range(config.iterations):
        if not bool(alive.any()):
            break
        if it and it % config.refresh_every == 0:
            obj.refresh(v)
        terms = obj.terms(v)
        per_pair = obj.total(terms)
        now = per_pair.detach()
        bad = (~torch.isfinite(now) | (now > config.divergence_factor * first_total.clamp_min(1.0))) & alive
        if bad.any():
            for i in torch.nonzero(bad).ravel().tolist():
                diverged[i] = (f"optimisation diverged at iteration {it} "
                               f"(loss {float(now[i]):.3g}, initially {float(first_total[i]):.3g})")
                done_at[i] = it
            alive &= ~bad
            _freeze(v, opt, bad, b, restore=True)
            if not bool(alive.any()):
                break
            # the others take this iteration's step as they would alone
            terms = obj.terms(v)
            per_pair = obj.total(terms)
            now = per_pair.detach()
        loss = torch.where(alive, per_pair, 0.0).sum()
        opt.zero_grad()
        loss.backward()
        if not bool(alive.all()):
            with torch.no_grad():  # a stopped pair never moves (a non-finite loss would give it NaN gradients)
                for x in v.values():
                    x.grad[~alive] = 0.0
        # a short warm-up (Adam's first steps move every parameter by about the learning rate),
        # then cosine decay to a tenth
        scale = warmup_cosine(it, WARMUP, config.iterations, start=1.0 / WARMUP, floor=0.1)
        for g, lr0 in zip(opt.param_groups, base):
            g["lr"] = lr0 * scale
        opt.step()
        history.append(now)
        # per-pair convergence: a pair whose loss changed by less than the tolerance over the last
        # 10 iterations is frozen, so a result does not depend on which pairs share its batch
        if it >= config.min_iterations and len(history) > 10:
            old = history[-11]
            rel = (old - now).abs() / old.abs().clamp_min(1e-12)
            stop = alive & (rel < config.tolerance)
            if stop.any():
                for i in torch.nonzero(stop).ravel().tolist():
                    converged[i] = True
                    done_at[i] = it + 1
                alive &= ~stop
                _freeze(v, opt, stop, b, restore=False)
    with torch.no_grad():
        obj.refresh(v)
        final = obj.terms(v)
        final_total = obj.total(final)
        R, tr, J, _ = obj.pose(v)
    out = []
    for i, p in enumerate(problems):
        T = p.num_frames
        r6 = v["r6"].detach()[i, :T].double().numpy()
        sol = PairSolution(
            joints=J[i, :T].double().numpy(), obj_R=rot6d_to_matrix(r6), obj_t=tr[i, :T].detach().double().numpy(),
            losses={**{k: float(final[k][i]) for k in TERMS}, "total": float(final_total[i])},
            initial_losses={**{k: float(first[k][i]) for k in TERMS}, "total": float(first_total[i])},
            iterations=done_at[i], converged=converged[i], diverged=diverged[i])
        out.append(sol)
    return out


def _freeze(v: dict[str, torch.Tensor], opt: torch.optim.Optimizer, which: torch.Tensor, b: _Batch,
            restore: bool) -> None:
    """Stop optimising the pairs in ``which``: clear their optimiser state (their gradients are
    zero from now on, so Adam leaves them where they are); ``restore`` also puts them back on their
    initial trajectory (a diverged pair)."""
    with torch.no_grad():
        for name, x in v.items():
            if restore:
                if name == "r6":
                    x[which] = b.r6_0[which]
                elif name == "t":
                    x[which] = b.t0[which]
                else:
                    x[which] = 0.0
            st = opt.state.get(x, {})
            for key in ("exp_avg", "exp_avg_sq"):
                if key in st:
                    st[key][which] = 0.0
