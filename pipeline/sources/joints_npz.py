"""The "joints npz" interchange format: one ``.npz`` per sequence that any user can write.

Keys (README, "Bring your own data"):
  joints      (T, 52, 3) float   world joint positions, metres, SMPL-H order (FACTS §1)
  obj_rot     (T, 3, 3) float    object rotation, world = R p + t ...
  obj_quat    (T, 4) float       ... or as quaternions (w, x, y, z); exactly one of the two
  obj_trans   (T, 3) float
  fps         scalar
  up_axis     "y", "z" or "auto" (found from the motion); the source's ``up_axis``, when the
              recipe gives one, overrides it (and the key may then be left out)
  object      str                mesh path, relative to the npz file
  optional: object_category (str; default: the mesh's folder name), texts (array of str),
  betas (B,), gender (str), hand_rot (T, 30)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..rotation import quat_to_matrix
from .record import MeshRef, RawSequence, canonicalise


def _str(data, key: str, path: Path, default: str | None = None) -> str:
    if key not in data:
        if default is not None:
            return default
        raise ValueError(f"{path.name}: missing key {key!r}")
    return str(np.asarray(data[key]).item() if np.asarray(data[key]).shape == () else data[key])


def read_joints_npz(path: str | Path, dataset: str = "joints_npz", *, up_axis: str | None = None) -> RawSequence:
    """Read one interchange file into a y-up, 30 fps :class:`RawSequence` (joints (T, 52, 3), obj_R
    (T, 3, 3), obj_t (T, 3)); ValueError names the bad key. ``up_axis`` ("y", "z", "auto") overrides
    the file's own ``up_axis`` entry; None uses the file's."""
    path = Path(path)
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as exc:
        raise ValueError(f"{path.name}: not a readable npz file ({exc})") from None
    with data:
        for key in ("joints", "obj_trans", "fps", "object") + (("up_axis",) if up_axis is None else ()):
            if key not in data:
                raise ValueError(f"{path.name}: missing key {key!r}")
        if ("obj_rot" in data) == ("obj_quat" in data):
            raise ValueError(f"{path.name}: give exactly one of 'obj_rot' (T, 3, 3) or 'obj_quat' (T, 4)")
        joints = np.asarray(data["joints"], dtype=np.float64)
        if "obj_rot" in data:
            R = np.asarray(data["obj_rot"], dtype=np.float64)
        else:
            q = np.asarray(data["obj_quat"], dtype=np.float64)
            if q.ndim != 2 or q.shape[1] != 4:
                raise ValueError(f"{path.name}: obj_quat: expected shape (T, 4), got {q.shape}")
            R = quat_to_matrix(q)
        mesh_path = (path.parent / _str(data, "object", path)).resolve()
        category = _str(data, "object_category", path, default=mesh_path.parent.name)
        texts = tuple(str(t) for t in np.atleast_1d(data["texts"])) if "texts" in data else ()
        seq = RawSequence(
            origin=str(path), dataset=dataset, joints=joints, obj_R=R,
            obj_t=np.asarray(data["obj_trans"], dtype=np.float64),
            fps=float(np.asarray(data["fps"])), texts=texts,
            betas=np.asarray(data["betas"], dtype=np.float64).ravel() if "betas" in data else None,
            gender=_str(data, "gender", path, default="") or None,
            hand_rot=np.asarray(data["hand_rot"], dtype=np.float64) if "hand_rot" in data else None,
            mesh=MeshRef(str(mesh_path), category),
        )
        up = _str(data, "up_axis", path) if up_axis is None else up_axis
    try:
        return canonicalise(seq, up)
    except ValueError as exc:
        raise ValueError(f"{path.name}: {exc}") from None


def list_joints_npz(folder: str | Path) -> list[Path]:
    return sorted(Path(folder).rglob("*.npz"))
