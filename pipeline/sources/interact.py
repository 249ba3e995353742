"""The InterAct layout (FACTS §7)::

    <root>/objects/<name>/<mesh file>
    <root>/sequences_canonical/<seq>/human.npz    poses (T, 156), betas, trans (T, 3), gender
                                     object.npz   angles (T, 3) axis-angle, trans (T, 3), name
                                     text.txt     one caption per line
                                     joints.npy   optional precomputed joints (T, 52, 3)

``sequences/`` is read when ``sequences_canonical/`` is absent. Sequences are 30 fps and y-up
(canonicalised) unless the source says otherwise (``up_axis`` "z", or "auto" to find it from the motion).
Joints come from ``joints.npy`` (or a ``joints`` array in human.npz), else from SMPL-H through
``smplx`` when a model folder is given; with neither, :class:`SmplhUnavailable` says so.
An object's category is its folder name without trailing digits and underscores.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..rotation import axis_angle_to_matrix
from .meshes import MESH_SUFFIXES
from .record import MeshRef, RawSequence, canonicalise
from .smplh import SmplhUnavailable, smplh_joints

FPS = 30.0


def category_of(object_name: str) -> str:
    return re.sub(r"[\d_]+$", "", object_name) or object_name


def sequence_dirs(root: str | Path) -> list[Path]:
    root = Path(root)
    base = root / "sequences_canonical"
    if not base.is_dir():
        base = root / "sequences"
    if not base.is_dir():
        raise ValueError(f"{root}: no sequences_canonical/ or sequences/ folder (InterAct layout)")
    return sorted(p for p in base.iterdir() if p.is_dir())


def object_mesh(root: Path, name: str) -> Path:
    folder = root / "objects" / name
    meshes = sorted(p for p in folder.glob("*") if p.suffix.lower() in MESH_SUFFIXES) if folder.is_dir() else []
    if not meshes:
        raise ValueError(f"object {name!r}: no mesh under {folder}")
    return meshes[0]


SAME_BODY = 0.005  # m: precomputed joints within this of the parameters' joints are theirs


def _same_body(smplh_dir, human: dict, joints: np.ndarray) -> bool:
    """Whether ``joints`` (T, 52, 3) are the SMPL-H body of ``human``'s parameters (every joint
    within :data:`SAME_BODY`); False when the model cannot compute them."""
    if "betas" not in human:
        return False
    try:
        mine = smplh_joints(smplh_dir, human["poses"], human["betas"], human["trans"], str(human.get("gender", "neutral")))
    except (ValueError, SmplhUnavailable):
        return False
    return bool(np.abs(mine - np.asarray(joints, np.float64)).max() < SAME_BODY)


def read_interact_sequence(seq_dir: str | Path, smplh_dir: str | Path | None = None,
                           dataset: str = "interact", *, up_axis: str = "y") -> RawSequence:
    """One sequence folder as a y-up, 30 fps :class:`RawSequence`: joints (T, 52, 3), obj_R (T, 3, 3)
    from the axis-angle ``angles`` (T, 3), obj_t (T, 3); world = R p_mesh + t with p_mesh in the
    frame of ``objects/<name>/``'s mesh. ``up_axis``: "y", "z" or "auto" (the folder's up axis).
    ValueError names the sequence and the bad file or key."""
    seq_dir = Path(seq_dir)
    root = seq_dir.parent.parent
    try:
        human = dict(np.load(seq_dir / "human.npz", allow_pickle=False))
        obj = dict(np.load(seq_dir / "object.npz", allow_pickle=False))
    except FileNotFoundError as exc:
        raise ValueError(f"{seq_dir.name}: missing {Path(exc.filename).name}") from None
    for key, d, f in (("angles", obj, "object.npz"), ("trans", obj, "object.npz"), ("name", obj, "object.npz")):
        if key not in d:
            raise ValueError(f"{seq_dir.name}: {f} has no {key!r}")
    from_params = False
    if (seq_dir / "joints.npy").is_file():
        joints = np.load(seq_dir / "joints.npy")
    elif "joints" in human:
        joints = human["joints"]
    elif smplh_dir is not None:
        for key in ("poses", "betas", "trans"):
            if key not in human:
                raise ValueError(f"{seq_dir.name}: human.npz has no {key!r}")
        joints = smplh_joints(smplh_dir, human["poses"], human["betas"], human["trans"],
                              str(human.get("gender", "neutral")))
        from_params = True
    else:
        raise SmplhUnavailable(
            f"{seq_dir.name}: no precomputed joints (joints.npy, or 'joints' in human.npz) and no SMPL-H "
            "model folder; give the source a smplh_dir or precompute the joints")
    name = str(np.asarray(obj["name"]).item())
    T = len(joints)
    body = {}
    if np.shape(human.get("poses")) == (T, 156) and np.shape(human.get("trans")) == (T, 3):
        # kept only when the joints are these parameters' (computed from them, or checked against
        # them with the model): a body that is not the joints' would be drawn and exported wrongly
        same = from_params or (smplh_dir is not None and _same_body(smplh_dir, human, joints))
        if same:
            body = {"body_poses": np.asarray(human["poses"], np.float32),
                    "body_trans": np.asarray(human["trans"], np.float32)}
    texts = ()
    if (seq_dir / "text.txt").is_file():
        texts = tuple(line.strip() for line in (seq_dir / "text.txt").read_text().splitlines() if line.strip())
    seq = RawSequence(
        origin=str(seq_dir), dataset=dataset, joints=np.asarray(joints, dtype=np.float64),
        obj_R=axis_angle_to_matrix(np.asarray(obj["angles"], dtype=np.float64)),
        obj_t=np.asarray(obj["trans"], dtype=np.float64), fps=FPS, texts=texts,
        betas=np.asarray(human["betas"], dtype=np.float64).ravel() if "betas" in human else None,
        gender=str(np.asarray(human["gender"]).item()) if "gender" in human else None,
        mesh=MeshRef(str(object_mesh(root, name)), category_of(name)), **body,
    )
    try:
        return canonicalise(seq, up_axis)
    except ValueError as exc:
        raise ValueError(f"{seq_dir.name}: {exc}") from None
