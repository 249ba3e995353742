"""The OMOMO / CHOIS pickle (FACTS §7): a joblib (or plain) pickle of {index: record}, each with
``seq_name``, ``betas``, ``gender``, ``trans`` (T, 3), ``root_orient`` (T, 3), ``pose_body`` (T, 63),
``obj_trans`` (T, 3, 1), ``obj_rot`` (T, 3, 3), ``obj_scale`` (T,); z-up (the source's ``up_axis``
can say otherwise, or "auto"), 30 fps. The object's world vertices are ``obj_rot @ (obj_scale * v) +
obj_trans`` for the mesh file's vertices v; the scale must be one number over the sequence.

Joints come from a ``joints`` (T, 52, 3) entry of the record when present, else from SMPL-H (with
flat hands) when a model folder is given. Object meshes are looked up in ``mesh_dir`` as
``<object>_cleaned_simplified.obj`` or ``<object>.<ext>``, where ``<object>`` is the second
``_``-separated field of ``seq_name`` (``sub3_largebox_011`` -> ``largebox``).

Pickles can run code when loaded: read only files you trust.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np

from .interact import category_of
from .meshes import MESH_SUFFIXES
from .record import MeshRef, RawSequence, canonicalise
from .smplh import SmplhUnavailable, smplh_joints

FPS = 30.0


def load_records(path: str | Path) -> list[dict]:
    path = Path(path)
    try:
        import joblib

        data = joblib.load(path)
    except ImportError:
        with open(path, "rb") as fh:
            data = pickle.load(fh)
    if isinstance(data, dict):
        return [data[k] for k in sorted(data)]
    if isinstance(data, list):
        return data
    raise ValueError(f"{path.name}: expected a dict or list of sequence records, got {type(data).__name__}")


def _mesh_for(mesh_dir: Path, obj_name: str) -> Path:
    for cand in [mesh_dir / f"{obj_name}_cleaned_simplified.obj"] + [mesh_dir / f"{obj_name}{s}" for s in MESH_SUFFIXES]:
        if cand.is_file():
            return cand
    raise ValueError(f"object {obj_name!r}: no mesh in {mesh_dir}")


def read_omomo_record(rec: dict, mesh_dir: str | Path, smplh_dir: str | Path | None = None,
                      origin: str = "", dataset: str = "omomo", *, up_axis: str = "z") -> RawSequence:
    """One record as a y-up, 30 fps :class:`RawSequence`: joints (T, 52, 3), obj_R (T, 3, 3), obj_t
    (T, 3) rotated from the record's ``up_axis`` ("z", "y" or "auto"); the mesh frame is the file's,
    scaled by ``obj_scale`` (:attr:`MeshRef.scale`). ValueError names the record and the bad key."""
    name = str(rec.get("seq_name", origin))
    for key in ("obj_trans", "obj_rot", "trans"):
        if key not in rec:
            raise ValueError(f"{name}: record has no {key!r}")
    if "joints" in rec:
        joints = np.asarray(rec["joints"], dtype=np.float64)
    elif smplh_dir is not None:
        T = len(rec["trans"])
        poses = np.concatenate([rec["root_orient"], rec["pose_body"], np.zeros((T, 90))], 1)
        joints = smplh_joints(smplh_dir, poses, rec["betas"], rec["trans"], str(rec.get("gender", "neutral")))
    else:
        raise SmplhUnavailable(f"{name}: the record has no 'joints' and no SMPL-H model folder was given "
                               "(sources[i].smplh_dir)")
    parts = name.split("_")
    obj_name = parts[1] if len(parts) > 1 else name
    scale = 1.0
    if "obj_scale" in rec:
        scales = np.asarray(rec["obj_scale"], dtype=np.float64).ravel()
        if scales.size == 0 or not np.isfinite(scales).all() or (scales <= 0).any():
            raise ValueError(f"{name}: obj_scale: must be positive finite numbers, got {scales[:5]}")
        if scales.max() - scales.min() > 1e-4 * scales.max():
            raise ValueError(f"{name}: obj_scale: varies over the sequence ({scales.min():.6g} to "
                             f"{scales.max():.6g}); one object mesh needs one scale")
        scale = float(scales.mean())
    seq = RawSequence(
        origin=origin or name, dataset=dataset, joints=joints,
        obj_R=np.asarray(rec["obj_rot"], dtype=np.float64),
        obj_t=np.asarray(rec["obj_trans"], dtype=np.float64).reshape(-1, 3), fps=FPS,
        texts=tuple(rec.get("texts", ())),
        betas=np.asarray(rec["betas"], dtype=np.float64).ravel() if "betas" in rec else None,
        gender=str(rec["gender"]) if "gender" in rec else None,
        mesh=MeshRef(str(_mesh_for(Path(mesh_dir), obj_name)), category_of(obj_name), scale),
    )
    try:
        return canonicalise(seq, up_axis)
    except ValueError as exc:
        raise ValueError(f"{name}: {exc}") from None
