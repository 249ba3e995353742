"""SMPL-H fitted to joints, and the AMASS-style export (``--format smplh``).

The fit finds SMPL-H parameters whose joints match a row's 52 joints: axis-angle poses (T, 156:
global orientation, 21 body, 15 + 15 hand joints, absolute, flat hand mean), translations (T, 3)
and one shape (the model's betas) for the sequence. SMPL-H's joints do not depend on the pose
correctives (they are regressed from the shaped template), so the fit runs forward kinematics on
the regressed rest joints, ``J(betas) = J_regressor (v_template + shapedirs betas)``, instead of
skinning 6,890 vertices; the residual it reports is measured by smplx's own forward pass.

Steps: the shape, on up to 24 frames spread over the sequence, by closed-form inverse kinematics
(:func:`analytic_rotations`) and linear least squares for the betas (:func:`shape_from_rotations`)
in turn; then every frame's poses from the closed form, refined by L-BFGS a chunk of frames at a
time (batched), with a small pull between neighbouring frames that ties each chunk to the last
frame of the one before. Runs on the CPU or a GPU (``device``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..rotation import smallest_rotation
from ..skeleton import NUM_JOINTS, PARENTS
from ..sources.smplh import (
    SmplhUnavailable,
    smplh_joints,
    smplh_model,
    smplh_model_file,
)
from .common import ExportError, npz_bytes

SHAPE_FRAMES = 24
SHAPE_ROUNDS = 50  # at most; they stop when the betas settle
CHUNK = 64
SMOOTH = 1e-6  # weight of the squared change of the joint rotations (Frobenius) between neighbouring frames
PRIOR = 1e-8  # weight of the squared pose (keeps the twist of under-determined joints small)
SHAPE_RIDGE = 1e-7  # m^2 per joint per unit beta^2: a beta of 3 must buy 1 mm of joint error (betas are N(0, 1))


@dataclass
class BodyFit:
    """A fit of one sequence: poses (T, 156), trans (T, 3), betas (B,) float64; gender the model's;
    the joint error of smplx's forward pass with these parameters (mean and max over frames and
    joints, metres)."""

    poses: np.ndarray
    trans: np.ndarray
    betas: np.ndarray
    gender: str
    mean_error: float
    max_error: float


def available_gender(model_dir: str | Path, gender: str | None) -> str:
    """The gender whose model file ``model_dir`` holds: the row's, else neutral, male, female."""
    for g in ([gender] if gender else []) + ["neutral", "male", "female"]:
        try:
            smplh_model_file(model_dir, g)
            return g
        except (SmplhUnavailable, ValueError):
            continue
    smplh_model_file(model_dir, "neutral")  # raises, naming what was looked for
    raise AssertionError("unreachable")


def check_model_dir(model_dir: str | Path | None, option: str = "--smplh-dir") -> None:
    """ExportError (naming ``option``) unless ``model_dir`` holds an SMPL-H model smplx can load."""
    if model_dir is None:
        raise ExportError(f"{option}: the smplh format fits SMPL-H to the joints and needs a folder of "
                          "SMPL-H model files (licensed: never shipped)")
    try:
        smplh_model(model_dir, available_gender(model_dir, None))
    except SmplhUnavailable as exc:
        raise ExportError(f"{option}: {exc}") from None


def with_body(rec, model_dir: str | Path):
    """``rec`` (a SequenceRecord) with SMPL-H parameters fitted to its joints (body_poses,
    body_trans, betas, gender) and the fit; a row that has parameters keeps them. The row's own
    betas, when it has some, are the body's shape (only the poses are fitted)."""
    if rec.body_poses is not None:
        return rec, None
    fit = fit_smplh(model_dir, rec.joints, rec.gender, betas=rec.betas)
    return replace(rec, body_poses=fit.poses.astype(np.float32), body_trans=fit.trans.astype(np.float32),
                   betas=fit.betas.astype(np.float32), gender=fit.gender), fit


def _kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotations (N, 3, 3) R minimising sum |R a_k - b_k|^2: a (N, K, 3), b (N, K, 3) offsets."""
    U, _, Vt = np.linalg.svd(np.swapaxes(a, 1, 2) @ b)
    d = np.sign(np.linalg.det(np.swapaxes(Vt, 1, 2) @ np.swapaxes(U, 1, 2)))
    D = np.zeros_like(U)
    D[:, 0, 0] = D[:, 1, 1] = 1
    D[:, 2, 2] = d
    return np.swapaxes(Vt, 1, 2) @ D @ np.swapaxes(U, 1, 2)


def analytic_rotations(rest: np.ndarray, joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form inverse kinematics: rest joints (52, 3), target joints (N, 52, 3) -> local and
    global joint rotations, each (N, 52, 3, 3). Down the tree, each joint's global rotation turns
    its rest offsets to its children onto the target's (Kabsch with several children, the smallest
    turn of the parent's prediction with one); joints without children keep their parent's rotation
    (no twist). Exact for joints of an SMPL-H body of these rest joints."""
    N = len(joints)
    children = {j: [c for c in range(NUM_JOINTS) if PARENTS[c] == j] for j in range(NUM_JOINTS)}
    G = np.zeros((N, NUM_JOINTS, 3, 3))
    local = np.tile(np.eye(3), (N, NUM_JOINTS, 1, 1))
    for j in range(NUM_JOINTS):
        parent = np.tile(np.eye(3), (N, 1, 1)) if j == 0 else G[:, PARENTS[j]]
        kids = children[j]
        r = rest[kids] - rest[j]  # (K, 3)
        d = joints[:, kids] - joints[:, j:j + 1]  # (N, K, 3)
        if len(kids) > 1:
            G[:, j] = _kabsch(np.broadcast_to(r, d.shape), d)
        elif kids:
            G[:, j] = smallest_rotation(np.einsum("nij,j->ni", parent, r[0]), d[:, 0]) @ parent
        else:
            G[:, j] = parent
        local[:, j] = np.swapaxes(parent, 1, 2) @ G[:, j]
    return local, G


def analytic_poses(rest: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """:func:`analytic_rotations` as axis-angle poses (N, 156)."""
    from ..rotation import matrix_to_axis_angle

    return matrix_to_axis_angle(analytic_rotations(rest, joints)[0]).reshape(len(joints), 156)


def shape_from_rotations(template: np.ndarray, dirs: np.ndarray, G: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """The betas (B,) that best place ``joints`` (N, 52, 3) given the global joint rotations G
    (N, 52, 3, 3), each frame's translation free: linear least squares, since with the rotations
    fixed the joints are linear in the rest joints ``template + dirs @ betas`` ((52, 3), (52, 3, B)),
    with a ridge (:data:`SHAPE_RIDGE`) that keeps the betas of a skeleton the model's shapes
    cannot reach from growing without bound (they are unit-variance coefficients)."""
    N, B = len(joints), dirs.shape[-1]
    A = np.zeros((N, NUM_JOINTS, 3))
    M = np.zeros((N, NUM_JOINTS, 3, B))
    A[:, 0], M[:, 0] = template[0], dirs[0]
    for j in range(1, NUM_JOINTS):
        p = PARENTS[j]
        A[:, j] = A[:, p] + G[:, p] @ (template[j] - template[p])
        M[:, j] = M[:, p] + np.einsum("nik,kb->nib", G[:, p], dirs[j] - dirs[p])
    centre = lambda x: x - x.mean(1, keepdims=True)  # (the translation drops out)
    lhs, rhs = centre(M).reshape(-1, B), (centre(joints) - centre(A)).reshape(-1)
    ridge = np.sqrt(SHAPE_RIDGE * N * NUM_JOINTS) * np.eye(B)
    return np.linalg.lstsq(np.concatenate([lhs, ridge]), np.concatenate([rhs, np.zeros(B)]), rcond=None)[0]


class _Skeleton:
    """SMPL-H's joints as a differentiable function of (poses, trans, betas), from the model's
    regressed rest joints and forward kinematics."""

    def __init__(self, model, device):
        import torch

        reg = model.J_regressor.detach().double()
        self.template = (reg @ model.v_template.detach().double()).to(device)  # (52, 3)
        dirs = model.shapedirs.detach().double()  # (V, 3, B)
        self.dirs = torch.einsum("jv,vcb->jcb", reg, dirs).to(device)  # (52, 3, B)
        self.num_betas = dirs.shape[-1]
        self.parents = [int(p) for p in PARENTS]

    def rest(self, betas):
        return self.template + self.dirs @ betas  # (52, 3)

    def __call__(self, poses, trans, betas):
        """poses (N, 156), trans (N, 3), betas (B,) -> joints (N, 52, 3)."""
        import torch

        from ..rotation import axis_angle_to_matrix_torch

        J = self.rest(betas)
        R = axis_angle_to_matrix_torch(poses.reshape(-1, NUM_JOINTS, 3))
        rots, pos = [R[:, 0]], [J[0].expand(len(poses), 3)]
        for j in range(1, NUM_JOINTS):
            p = self.parents[j]
            rots.append(rots[p] @ R[:, j])
            pos.append(pos[p] + (rots[p] @ (J[j] - J[p])[:, None])[..., 0])
        return torch.stack(pos, 1) + trans[:, None]


def _lbfgs(params, loss_fn, iterations: int):
    import torch

    opt = torch.optim.LBFGS(params, lr=1.0, max_iter=iterations, line_search_fn="strong_wolfe",
                            tolerance_grad=1e-10, tolerance_change=1e-14, history_size=50)

    def closure():
        opt.zero_grad()
        loss = loss_fn()
        loss.backward()
        return loss

    opt.step(closure)


def fit_smplh(model_dir: str | Path, joints: np.ndarray, gender: str | None = None, *, device: str | None = None,
              chunk: int = CHUNK, iterations: int = 60, betas: np.ndarray | None = None) -> BodyFit:
    """SMPL-H parameters whose joints match ``joints`` (T, 52, 3), our order, metres (module
    docstring). ``gender``: the row's (None: the first model file found of neutral, male, female).
    ``betas`` (B,): the body's known shape (padded or cut to the model's; only the poses are then
    fitted), or None to fit it.
    ``device``: a torch device (default: CUDA when available). SmplhUnavailable without a model."""
    import torch

    from ..rotation import axis_angle_to_matrix_torch

    joints = np.asarray(joints, np.float64)
    if joints.ndim != 3 or joints.shape[1:] != (NUM_JOINTS, 3) or len(joints) == 0:
        raise ValueError(f"joints: expected shape (T, 52, 3), got {joints.shape}")
    if not np.isfinite(joints).all():
        raise ValueError("joints: not finite")
    gender = available_gender(model_dir, gender)
    model, _ = smplh_model(model_dir, gender)
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    sk = _Skeleton(model, device)
    target = torch.from_numpy(joints).to(device)
    T = len(target)

    def start(frames, betas):
        rest = sk.rest(betas).cpu().numpy()
        poses = analytic_poses(rest, joints[frames.cpu().numpy()])
        trans = joints[frames.cpu().numpy(), 0] - rest[0]
        return (torch.from_numpy(poses).to(device), torch.from_numpy(trans).to(device))

    def solve(frames, poses, trans, betas, before=None):
        poses, trans = poses.clone().requires_grad_(True), trans.clone().requires_grad_(True)

        def loss():
            err = ((sk(poses, trans, betas) - target[frames]) ** 2).sum(-1).mean()
            chain = poses if before is None else torch.cat([before[None], poses])
            smooth = 0.0
            if len(chain) > 1:  # on rotation matrices: axis-angle jumps where the angle passes pi
                R = axis_angle_to_matrix_torch(chain.reshape(len(chain), NUM_JOINTS, 3))
                smooth = ((R[1:] - R[:-1]) ** 2).sum((-1, -2, -3)).mean()
            return err + SMOOTH * smooth + PRIOR * (poses[:, 3:] ** 2).sum(-1).mean() 

        _lbfgs([poses, trans], loss, iterations)
        return poses.detach(), trans.detach()

    # the shape: closed-form rotations and least-squares betas in turn, on frames spread over the sequence
    sample = np.unique(np.linspace(0, T - 1, min(T, SHAPE_FRAMES)).round().astype(int))
    template, dirs = sk.template.cpu().numpy(), sk.dirs.cpu().numpy()
    if betas is not None:
        b = np.zeros(sk.num_betas)
        given = np.asarray(betas, np.float64).ravel()[: sk.num_betas]
        b[: len(given)] = given
    else:
        b = np.zeros(sk.num_betas)
        for _ in range(SHAPE_ROUNDS):
            _, G = analytic_rotations(template + dirs @ b, joints[sample])
            b, before = shape_from_rotations(template, dirs, G, joints[sample]), b
            if np.abs(b - before).max() < 1e-6:
                break
    betas = torch.from_numpy(b).to(device)
    # the poses, a chunk of frames at a time, each chunk tied to the last frame of the one before
    poses = torch.zeros(T, 156, dtype=torch.float64, device=device)
    trans = torch.zeros(T, 3, dtype=torch.float64, device=device)
    last = None
    for a in range(0, T, chunk):
        frames = torch.arange(a, min(a + chunk, T), device=device)
        p, t = start(frames, betas)
        p, t = solve(frames, p, t, betas, before=last)
        poses[frames], trans[frames] = p, t
        last = p[-1]
    poses_np, trans_np, betas_np = (x.cpu().numpy() for x in (poses, trans, betas))
    err = np.linalg.norm(smplh_joints(model_dir, poses_np, betas_np, trans_np, gender) - joints, axis=-1)
    return BodyFit(poses_np, trans_np, betas_np, gender, float(err.mean()), float(err.max()))


class SmplhWriter:
    """``sequences/<sequence id>.npz`` per row, AMASS-style: poses (T, 156), trans (T, 3), betas
    (B,), gender, mocap_framerate; and beside them the row's object motion (obj_rot (T, 3, 3),
    obj_trans (T, 3)), object_id, object_category and texts. A row with SMPL-H parameters keeps
    them; the others are fitted. The joint error of each (mean and max, mm, and whether it was
    fitted) goes to the manifest."""

    name, version = "smplh", 1

    def __init__(self, output, model_dir):
        self.output, self.model_dir = output, model_dir
        self.residuals: dict[str, dict] = {}

    def add(self, rec, tally) -> None:
        fit = None
        if rec.body_poses is not None:  # the row's own parameters: measured, not refitted
            betas = rec.betas if rec.betas is not None else np.zeros(10, np.float32)
            gender = available_gender(self.model_dir, rec.gender)
            try:
                err = np.linalg.norm(smplh_joints(self.model_dir, rec.body_poses, betas, rec.body_trans, gender)
                                     - rec.joints, axis=-1)
                fit = BodyFit(rec.body_poses, rec.body_trans, betas, gender, float(err.mean()), float(err.max()))
            except ValueError:  # more betas than this model takes: fitted to the joints instead
                rec = replace(rec, body_poses=None, body_trans=None, betas=None)
        fitted = fit is None
        if fitted:
            try:
                _, fit = with_body(rec, self.model_dir)
            except ValueError as exc:
                tally.skip(f"no SMPL-H fit ({exc})")
                return
        self.output.write(f"sequences/{rec.sequence_id}.npz", npz_bytes({
            "poses": fit.poses, "trans": fit.trans, "betas": fit.betas, "gender": np.array(fit.gender),
            "mocap_framerate": np.float64(rec.fps), "obj_rot": rec.obj_R, "obj_trans": rec.obj_t,
            "object_id": np.array(rec.object_id), "object_category": np.array(rec.object_category),
            "texts": np.array(list(rec.texts), dtype=str)}))
        self.residuals[rec.sequence_id] = {"mean_mm": round(fit.mean_error * 1e3, 3),
                                           "max_mm": round(fit.max_error * 1e3, 3), "fitted": fitted}

    def finish(self) -> dict:
        means = [r["mean_mm"] for r in self.residuals.values()]
        summary = {"mean_mm": round(float(np.mean(means)), 3) if means else None,
                   "max_mm": max((r["max_mm"] for r in self.residuals.values()), default=None)}
        return {"fit_residual": summary, "fit_residuals": self.residuals}
