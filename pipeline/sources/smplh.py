"""SMPL-H joints through the ``smplx`` package, only when the user gives a model folder.

The model files are licensed and never shipped or downloaded; without them, sources must bring
precomputed joints. A model folder holds ``smplh/SMPLH_<GENDER>.pkl`` (the layout ``smplx.create``
expects) or ``.npz``; the files may also lie in the folder itself. Poses are absolute axis-angle
(AMASS / InterAct convention: ``flat_hand_mean``, no PCA), so zero hand poses are flat hands.
The joints come out in smplx's SMPL-H order, which is ours (FACTS §1): 22 body joints, then 15
left-hand and 15 right-hand joints (index, middle, pinky, ring, thumb; three each).
"""

from __future__ import annotations

import contextlib
import io
from functools import lru_cache
from pathlib import Path

import numpy as np

from ..skeleton import GENDERS


class SmplhUnavailable(ValueError):
    """Neither precomputed joints nor a usable SMPL-H model folder."""


FORWARD_CHUNK = 256  # frames per smplx forward pass


def smplh_model_file(model_dir: str | Path, gender: str = "neutral") -> Path:
    """The SMPL-H model file of ``gender`` in ``model_dir``: ``smplh/SMPLH_<GENDER>.pkl`` or
    ``.npz``, or the same names directly in ``model_dir``. SmplhUnavailable lists what was tried."""
    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        raise SmplhUnavailable(f"SMPL-H model folder not found: {model_dir}")
    g = (gender or "neutral").strip().lower()
    if g not in GENDERS:
        raise ValueError(f"gender: must be one of {list(GENDERS)}, got {gender!r}")
    tried = [folder / f"SMPLH_{g.upper()}.{ext}" for folder in (model_dir / "smplh", model_dir)
             for ext in ("pkl", "npz")]
    for path in tried:
        if path.is_file():
            return path
    raise SmplhUnavailable(f"no SMPL-H model for gender {g!r} in {model_dir} (looked for "
                           + ", ".join(str(p.relative_to(model_dir)) for p in tried) + ")")


@lru_cache(maxsize=4)
def _load(path: str, stamp: tuple[int, int], num_betas: int):
    import smplx

    with contextlib.redirect_stdout(io.StringIO()):  # smplx prints notes on the shape space
        return smplx.create(path, model_type="smplh", ext=Path(path).suffix[1:], num_betas=num_betas,
                            use_pca=False, flat_hand_mean=True, batch_size=1).eval()


def smplh_model(model_dir: str | Path, gender: str = "neutral", num_betas: int = 10):
    """The smplx SMPL-H model of ``gender`` in ``model_dir`` (cached while its file is unchanged) and
    its file. SmplhUnavailable when smplx is missing or the file cannot be loaded."""
    try:
        import smplx  # noqa: F401
    except ImportError:
        raise SmplhUnavailable("SMPL-H needs the 'smplx' package (pip install 'light-hoi[smplh]')") from None
    path = smplh_model_file(model_dir, gender)
    st = path.stat()
    try:
        return _load(str(path), (st.st_mtime_ns, st.st_size), num_betas), path
    except Exception as exc:  # noqa: BLE001 -- smplx raises whatever a bad file makes it raise
        raise SmplhUnavailable(f"cannot load SMPL-H from {path}: {exc}") from None


def smplh_joints(model_dir: str | Path, poses: np.ndarray, betas: np.ndarray, trans: np.ndarray,
                 gender: str = "neutral") -> np.ndarray:
    """Joint positions (T, 52, 3) of SMPL-H (our joint order) from poses (T, 156) axis-angle
    (global orient, 21 body, 15 left-hand, 15 right-hand joints), betas (B,) and trans (T, 3).

    Betas beyond the model's shape space must be zero (smplx reads at most 10 unless the file holds
    300); fewer are padded with zeros. ValueError names the bad argument; SmplhUnavailable says
    why the model cannot be used."""
    joints, _, _ = _forward(model_dir, poses, betas, trans, gender)
    return joints


def smplh_mesh(model_dir: str | Path, poses: np.ndarray, betas: np.ndarray, trans: np.ndarray,
               gender: str = "neutral") -> tuple[np.ndarray, np.ndarray]:
    """The SMPL-H body's surface for the same arguments as :func:`smplh_joints`: vertices
    (T, V, 3) float32, metres, and the model's faces (F, 3)."""
    _, vertices, model = _forward(model_dir, poses, betas, trans, gender)
    return vertices, np.asarray(model.faces, np.int64)


def _forward(model_dir, poses, betas, trans, gender):
    try:
        import smplx  # noqa: F401
        import torch
    except ImportError:
        raise SmplhUnavailable("computing joints from SMPL-H needs the 'smplx' package "
                               "(pip install 'light-hoi[smplh]')") from None
    poses = np.array(poses, dtype=np.float32)  # a copy: torch wants writable arrays
    if poses.ndim != 2 or poses.shape[1] != 156:
        raise ValueError(f"poses: expected shape (T, 156), got {poses.shape}")
    T = poses.shape[0]
    trans = np.array(trans, dtype=np.float32)
    if trans.shape != (T, 3):
        raise ValueError(f"trans: expected shape ({T}, 3), got {trans.shape}")
    b = np.asarray(betas, dtype=np.float32).ravel()
    model, path = smplh_model(model_dir, gender, max(len(b), 1))
    nb = int(model.num_betas)
    if len(b) > nb:
        if np.abs(b[nb:]).max() > 1e-6:
            raise ValueError(f"betas: {len(b)} shape coefficients, but the SMPL-H model {path.name} "
                             f"takes {nb}; the ones beyond are not zero")
        b = b[:nb]
    b = np.pad(b, (0, nb - len(b)))
    joints, vertices = [], []
    with torch.no_grad():
        for a in range(0, T, FORWARD_CHUNK):  # skinning holds ~2.5 MB a frame: bounded by chunks
            p, t = poses[a:a + FORWARD_CHUNK], trans[a:a + FORWARD_CHUNK]
            out = model(
                betas=torch.from_numpy(np.tile(b, (len(p), 1))),
                global_orient=torch.from_numpy(p[:, :3]),
                body_pose=torch.from_numpy(p[:, 3:66]),
                left_hand_pose=torch.from_numpy(p[:, 66:111]),
                right_hand_pose=torch.from_numpy(p[:, 111:156]),
                transl=torch.from_numpy(t),
            )
            joints.append(out.joints[:, :52].numpy().astype(np.float64))
            vertices.append(out.vertices.numpy().astype(np.float32))
    return np.concatenate(joints), np.concatenate(vertices), model
