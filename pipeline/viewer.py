"""Looking at one sequence: an interactive HTML page (play / pause, time slider, drag to orbit,
nothing fetched: the motion and the mesh are embedded) or an animation file (GIF through Pillow,
MP4 through an ffmpeg binary). Works on any sequence row, source, augmented or generated.

The page draws like :mod:`pipeline.render`: the same camera model (fitted to the whole motion),
ground grid, flat-shaded object with back faces culled, bones coloured left / right / centre, and
joints in contact as green dots.
"""

from __future__ import annotations

import base64
import io
import json
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from html import escape
from pathlib import Path

import numpy as np

from .render import (
    BACKGROUND,
    BODY,
    CENTRE,
    CONTACT,
    GRID,
    GROUND,
    LEFT,
    LIGHT,
    OBJECT,
    RIGHT,
    Scene,
    fit_camera,
    render,
    scene_points,
    world_vertices,
)
from .shards.files import write_file
from .skeleton import BONES, JOINT_NAMES

FORMATS = (".html", ".gif", ".mp4")


@dataclass
class ViewerSequence:
    """One sequence to show: joints (T, 52, 3), obj_R (T, 3, 3), obj_t (T, 3), contacts (T, 52)
    bool or None, the object mesh vertices (V, 3) in its own frame with faces (F, 3) (None: no
    object), fps, a title and caption lines for the page, and the body's surface when there is
    one (vertices (T, V', 3) world, faces (F', 3)): it is drawn instead of the bones."""

    joints: np.ndarray
    obj_R: np.ndarray | None
    obj_t: np.ndarray | None
    vertices: np.ndarray | None
    faces: np.ndarray | None
    contacts: np.ndarray | None = None
    fps: float = 30.0
    title: str = "sequence"
    caption: tuple[str, ...] = ()
    body_vertices: np.ndarray | None = None
    body_faces: np.ndarray | None = None

    def __post_init__(self):
        self.joints = np.asarray(self.joints, np.float32)
        if self.joints.ndim != 3 or self.joints.shape[1:] != (52, 3) or len(self.joints) == 0:
            raise ValueError(f"joints: expected shape (T, 52, 3) with T >= 1, got {self.joints.shape}")
        T = len(self.joints)
        if self.vertices is not None:
            if self.obj_R is None or np.shape(self.obj_R) != (T, 3, 3):
                raise ValueError(f"obj_R: expected shape ({T}, 3, 3), got {np.shape(self.obj_R)}")
            if self.obj_t is None or np.shape(self.obj_t) != (T, 3):
                raise ValueError(f"obj_t: expected shape ({T}, 3), got {np.shape(self.obj_t)}")
            if np.ndim(self.vertices) != 2 or np.shape(self.vertices)[1] != 3:
                raise ValueError(f"vertices: expected shape (V, 3), got {np.shape(self.vertices)}")
            if self.faces is None or np.ndim(self.faces) != 2 or np.shape(self.faces)[1] != 3:
                raise ValueError(f"faces: expected shape (F, 3), got {np.shape(self.faces)}")
        if self.contacts is not None and np.shape(self.contacts) != (T, 52):
            raise ValueError(f"contacts: expected shape ({T}, 52), got {np.shape(self.contacts)}")
        if not self.fps > 0:
            raise ValueError(f"fps: must be positive, got {self.fps}")
        if self.body_vertices is not None:
            if np.ndim(self.body_vertices) != 3 or np.shape(self.body_vertices)[0] != T or np.shape(self.body_vertices)[2] != 3:
                raise ValueError(f"body_vertices: expected shape ({T}, V, 3), got {np.shape(self.body_vertices)}")
            if self.body_faces is None or np.ndim(self.body_faces) != 2 or np.shape(self.body_faces)[1] != 3:
                raise ValueError(f"body_faces: expected shape (F, 3), got {np.shape(self.body_faces)}")

    @property
    def num_frames(self) -> int:
        return len(self.joints)

    def scene(self, t: int) -> Scene:
        verts = None if self.vertices is None else world_vertices(self.vertices, self.obj_R[t], self.obj_t[t])
        body = None if self.body_vertices is None else self.body_vertices[t]
        return Scene(self.joints[t], verts, self.faces, None if self.contacts is None else self.contacts[t],
                     body, self.body_faces)


def from_dataset(location: str, sequence_id: str, smplh_dir: str | Path | None = None) -> ViewerSequence:
    """The row ``sequence_id`` of the dataset at ``location`` and its object's mesh; KeyError
    naming close ids when there is no such row. With ``smplh_dir`` (SMPL-H model files), the body's
    surface too: from the row's SMPL-H parameters, or fitted to its joints when it has none."""
    import pyarrow as pa
    import pyarrow.compute as pc

    from .records import records_from_table
    from .shards.columns import to_frames
    from .shards.dataset import Dataset

    ds = Dataset.open(location)
    seqs = ds.read("sequences")
    hit = seqs.filter(pc.equal(seqs.column("sequence_id"), pa.scalar(sequence_id)))
    if hit.num_rows == 0:
        ids = seqs.column("sequence_id").to_pylist()
        near = [i for i in ids if i.startswith(sequence_id[:6])][:5] or ids[:5]
        raise KeyError(f"sequence_id: no sequence {sequence_id!r} in {location} ({len(ids)} sequences"
                       + (f"; for example {', '.join(near)})" if near else ")"))
    rec = records_from_table(hit)[0]
    objs = ds.read("objects")
    obj = objs.filter(pc.equal(objs.column("object_id"), pa.scalar(rec.object_id)))
    verts = faces = None
    name = rec.object_id
    if obj.num_rows:
        verts = to_frames(obj.column("vertices"), 3)[0]
        faces = to_frames(obj.column("faces"), 3)[0]
        name = obj.column("name")[0].as_py()
    q = rec.quality
    metrics = ", ".join(f"{k} {v:.4g}" for k, v in q.metrics.items() if v is not None)
    caption = (f"{rec.provenance.kind} · {rec.object_category} · object {name} · {rec.num_frames} frames at "
               f"{rec.fps:g} fps · split {rec.split}",
               f"source {rec.source_sequence_id}" + (f" · {'accepted' if q.accepted else 'rejected: ' + str(q.reject_reason)}"),
               *(f"“{t}”" for t in rec.texts[:3]), *([metrics] if metrics else []))
    body_v = body_f = None
    if smplh_dir is not None:
        from .export.smplh import available_gender, with_body
        from .sources.smplh import smplh_mesh

        body, fit = with_body(rec, smplh_dir)
        betas = body.betas if body.betas is not None else np.zeros(10, np.float32)
        body_v, body_f = smplh_mesh(smplh_dir, body.body_poses, betas, body.body_trans,
                                    available_gender(smplh_dir, body.gender))
        caption += ((f"body: SMPL-H fitted to the joints, {fit.mean_error * 1e3:.1f} mm mean joint error" if fit else
                     "body: the row's SMPL-H parameters"),)
    return ViewerSequence(rec.joints, rec.obj_R, rec.obj_t, verts, faces, rec.contacts, rec.fps, rec.sequence_id,
                          caption, body_v, body_f)


def _motion_points(seq: ViewerSequence, frames: int = 24) -> np.ndarray:
    """Points bounding the whole motion (``frames`` frames spread over it), for one fixed camera."""
    T = seq.num_frames
    return scene_points([seq.scene(t) for t in np.linspace(0, T - 1, min(T, frames)).round().astype(int)])


def _b64(a: np.ndarray, dtype) -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype=dtype).tobytes()).decode()


def html_page(seq: ViewerSequence, width: int = 720, height: int = 540) -> str:
    """The interactive viewer of ``seq`` as one self-contained HTML document."""
    T = seq.num_frames
    all_pts = _motion_points(seq)
    cam = fit_camera(all_pts, width, height)
    lo, hi = all_pts.min(0) - 0.5, all_pts.max(0) + 0.5
    has_obj = seq.vertices is not None
    data = {
        "T": T, "fps": float(seq.fps), "width": width, "height": height, "camera": cam.to_dict(),
        "ground": [lo.tolist(), hi.tolist()],
        "joints": _b64(seq.joints.reshape(-1), np.float32),
        "rot": _b64(np.asarray(seq.obj_R).reshape(-1), np.float32) if has_obj else None,
        "trans": _b64(np.asarray(seq.obj_t).reshape(-1), np.float32) if has_obj else None,
        "verts": _b64(np.asarray(seq.vertices).reshape(-1), np.float32) if has_obj else None,
        "faces": _b64(np.asarray(seq.faces).reshape(-1), np.int32) if has_obj else None,
        "contacts": _b64(np.asarray(seq.contacts).reshape(-1), np.uint8) if seq.contacts is not None else None,
        **_body_data(seq),
        "bones": BONES.tolist(),
        "boneColour": [_rgb(LEFT if JOINT_NAMES[c].startswith("left") else RIGHT if JOINT_NAMES[c].startswith("right")
                            else CENTRE) for c, _ in BONES],
        "finger": [bool(c >= 22) for c, _ in BONES], "head": JOINT_NAMES.index("head"),
        "colours": {"background": _rgb(BACKGROUND), "ground": _rgb(GROUND), "grid": _rgb(GRID),
                    "object": list(OBJECT), "contact": _rgb(CONTACT), "centre": _rgb(CENTRE)},
        "light": LIGHT.tolist(),
    }
    caption = "".join(f"<div>{escape(c)}</div>" for c in seq.caption)
    return (_PAGE.replace("__TITLE__", escape(seq.title)).replace("__CAPTION__", caption)
            .replace("__W__", str(width)).replace("__H__", str(height)).replace("__MAX__", str(T - 1))
            .replace("__DATA__", json.dumps(data).replace("</", "<\\/")).replace("__SCRIPT__", _SCRIPT))


def _body_data(seq: ViewerSequence) -> dict:
    """The body's surface for the page: vertices as 16-bit steps of their bounding box (0.05 mm
    for a 3 m box; half the bytes of float32), faces int32; nothing when there is no body."""
    if seq.body_vertices is None:
        return {"body": None}
    v = np.asarray(seq.body_vertices, np.float64)
    lo, hi = v.min((0, 1)), v.max((0, 1))
    q = np.round((v - lo) / np.maximum(hi - lo, 1e-9) * 65535).astype(np.uint16)
    return {"body": {"nv": int(v.shape[1]), "lo": lo.tolist(), "step": (np.maximum(hi - lo, 1e-9) / 65535).tolist(),
                     "verts": _b64(q.reshape(-1), np.uint16), "faces": _b64(np.asarray(seq.body_faces).reshape(-1), np.int32),
                     "colour": list(BODY)}}


def _rgb(c) -> str:
    return "rgb({},{},{})".format(*c)


def frames(seq: ViewerSequence, size: tuple[int, int] = (400, 300), step: int = 1):
    """Rendered frames (Pillow images) of every ``step``-th frame, from one camera fitted to the
    whole motion."""
    T = seq.num_frames
    pts = _motion_points(seq)
    cam = fit_camera(pts, *size)
    extent = (pts.min(0) - 0.5, pts.max(0) + 0.5)
    for t in range(0, T, max(1, step)):
        yield render(seq.scene(t), cam, ground_extent=extent)


def ffmpeg_binary() -> str | None:
    """An ffmpeg executable: imageio-ffmpeg's bundled one, else one on PATH."""
    try:
        import imageio_ffmpeg

        return imageio_ffmpeg.get_ffmpeg_exe()
    except Exception:  # noqa: BLE001 -- not installed, or its binary missing: try PATH
        return shutil.which("ffmpeg")


def write_animation(seq: ViewerSequence, path: str | Path, fps: float | None = None,
                    size: tuple[int, int] = (400, 300)) -> Path:
    """Write ``seq`` as ``.gif``, ``.mp4`` or ``.html`` (by the suffix of ``path``); returns the path.

    fps: frames per second of the animation (at most the sequence's; frames are skipped to reach
    it); default 15 for GIF, the sequence's rate for MP4."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in FORMATS:
        raise ValueError(f"out: expected a file ending in one of {', '.join(FORMATS)}, got {path.name!r}")
    if suffix == ".html":
        write_file(path, html_page(seq).encode())
        return path
    rate = min(float(fps or (15.0 if suffix == ".gif" else seq.fps)), seq.fps)
    step = max(1, int(round(seq.fps / rate)))
    rate = seq.fps / step
    if suffix == ".gif":
        images = [im.quantize(colors=128, method=2) for im in frames(seq, size, step)]
        buf = io.BytesIO()
        images[0].save(buf, format="GIF", save_all=True, append_images=images[1:], duration=int(round(1000 / rate)),
                       loop=0, optimize=False)
        write_file(path, buf.getvalue())
        return path
    with tempfile.TemporaryDirectory(prefix="light-hoi-mp4-") as scratch:
        tmp = Path(scratch) / path.name
        exe = ffmpeg_binary()
        if exe is None:
            raise RuntimeError("out: writing .mp4 needs ffmpeg (pip install imageio-ffmpeg, or ffmpeg on PATH); "
                               "a .gif needs nothing more")
        w, h = size[0] // 2 * 2, size[1] // 2 * 2  # yuv420p wants even sizes
        cmd = [exe, "-v", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w}x{h}", "-r", f"{rate:g}",
               "-i", "-", "-c:v", "libx264", "-pix_fmt", "yuv420p", "-movflags", "+faststart", "-f", "mp4", str(tmp)]
        proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stderr=subprocess.PIPE)
        try:
            for im in frames(seq, (w, h), step):
                proc.stdin.write(im.tobytes())
            proc.stdin.close()
        except BrokenPipeError:
            pass
        err = proc.stderr.read().decode(errors="replace")
        if proc.wait() != 0:
            raise RuntimeError(f"ffmpeg failed: {err.strip()[-500:]}")
        write_file(path, tmp.read_bytes())  # ffmpeg writes a file; it lands whole
    return path


_PAGE = """<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>__TITLE__ — light-hoi viewer</title>
<style>body{font:14px system-ui,Helvetica,Arial,sans-serif;margin:16px;color:#222}
#bar{display:flex;gap:10px;align-items:center;margin:8px 0;width:__W__px}#frame{flex:1}
button{min-width:70px;padding:4px 10px}canvas{border:1px solid #ddd;cursor:grab;display:block}
.cap{color:#555;font-size:12px;max-width:__W__px}.mono{font-family:ui-monospace,Menlo,monospace}</style></head>
<body><h2 class="mono">__TITLE__</h2><div class="cap">__CAPTION__</div>
<canvas id="view" width="__W__" height="__H__"></canvas>
<div id="bar"><button id="play" type="button">Play</button>
<input id="frame" type="range" min="0" max="__MAX__" value="0" step="1" aria-label="frame">
<span id="label" class="mono"></span><select id="speed" aria-label="speed"><option value="0.25">0.25×</option>
<option value="0.5">0.5×</option><option value="1" selected>1×</option><option value="2">2×</option></select></div>
<div class="cap">Drag to orbit, wheel to zoom, space to play / pause, arrow keys to step.</div>
<script id="data" type="application/json">__DATA__</script>
<script>__SCRIPT__</script></body></html>
"""

_SCRIPT = r"""
(function () {
  "use strict";
  const D = JSON.parse(document.getElementById("data").textContent);
  function bytes(b64) { const s = atob(b64), a = new Uint8Array(s.length); for (let i = 0; i < s.length; i++) a[i] = s.charCodeAt(i); return a.buffer; }
  const J = new Float32Array(bytes(D.joints));
  const R = D.rot ? new Float32Array(bytes(D.rot)) : null, Tr = D.trans ? new Float32Array(bytes(D.trans)) : null;
  const V = D.verts ? new Float32Array(bytes(D.verts)) : null, F = D.faces ? new Int32Array(bytes(D.faces)) : null;
  const C = D.contacts ? new Uint8Array(bytes(D.contacts)) : null;
  const BQ = D.body ? new Uint16Array(bytes(D.body.verts)) : null, BF = D.body ? new Int32Array(bytes(D.body.faces)) : null;
  const bworld = new Float32Array(D.body ? D.body.nv * 3 : 0);
  const canvas = document.getElementById("view"), ctx = canvas.getContext("2d");
  const slider = document.getElementById("frame"), label = document.getElementById("label");
  const playBtn = document.getElementById("play"), speed = document.getElementById("speed");
  const cam0 = D.camera, target = cam0.target;
  let dx = cam0.eye[0] - target[0], dy = cam0.eye[1] - target[1], dz = cam0.eye[2] - target[2];
  let dist = Math.hypot(dx, dy, dz), az = Math.atan2(dx, dz), el = Math.asin(dy / dist);
  let frame = 0, playing = false, last = null, acc = 0;
  const nv = V ? V.length / 3 : 0, world = new Float32Array(nv * 3);

  function basis() {
    const eye = [target[0] + dist * Math.cos(el) * Math.sin(az), target[1] + dist * Math.sin(el), target[2] + dist * Math.cos(el) * Math.cos(az)];
    let f = [target[0] - eye[0], target[1] - eye[1], target[2] - eye[2]];
    const fl = Math.hypot(f[0], f[1], f[2]); f = f.map(x => x / fl);
    let r = [-f[2], 0, f[0]]; const rl = Math.hypot(r[0], r[2]) || 1e-12; r = r.map(x => x / rl);
    const u = [r[1] * f[2] - r[2] * f[1], r[2] * f[0] - r[0] * f[2], r[0] * f[1] - r[1] * f[0]];
    return { eye, r, u, f, focal: 0.5 * D.height / Math.tan(cam0.fov * Math.PI / 360) };
  }
  function proj(B, x, y, z) {
    const px = x - B.eye[0], py = y - B.eye[1], pz = z - B.eye[2];
    const cx = px * B.r[0] + py * B.r[1] + pz * B.r[2], cy = px * B.u[0] + py * B.u[1] + pz * B.u[2];
    const cz = px * B.f[0] + py * B.f[1] + pz * B.f[2], d = Math.max(cz, 1e-3);
    return [0.5 * D.width + B.focal * cx / d, 0.5 * D.height - B.focal * cy / d, cz];
  }
  function faces(B, world, F, oc, prims) {
    for (let k = 0; k < F.length; k += 3) {
      const a = 3 * F[k], b = 3 * F[k + 1], c = 3 * F[k + 2];
      const ux = world[b] - world[a], uy = world[b + 1] - world[a + 1], uz = world[b + 2] - world[a + 2];
      const vx = world[c] - world[a], vy = world[c + 1] - world[a + 1], vz = world[c + 2] - world[a + 2];
      let nx_ = uy * vz - uz * vy, ny_ = uz * vx - ux * vz, nz_ = ux * vy - uy * vx;
      const nl = Math.hypot(nx_, ny_, nz_) || 1e-12; nx_ /= nl; ny_ /= nl; nz_ /= nl;
      const gx = (world[a] + world[b] + world[c]) / 3 - B.eye[0], gy = (world[a + 1] + world[b + 1] + world[c + 1]) / 3 - B.eye[1], gz = (world[a + 2] + world[b + 2] + world[c + 2]) / 3 - B.eye[2];
      if (nx_ * gx + ny_ * gy + nz_ * gz >= 0) continue;
      const pa = proj(B, world[a], world[a + 1], world[a + 2]), pb = proj(B, world[b], world[b + 1], world[b + 2]), pc = proj(B, world[c], world[c + 1], world[c + 2]);
      const s = 0.38 + 0.62 * Math.max(0, Math.min(1, nx_ * D.light[0] + ny_ * D.light[1] + nz_ * D.light[2]));
      prims.push([(pa[2] + pb[2] + pc[2]) / 3, 0, pa, pb, pc, "rgb(" + Math.floor(oc[0] * s) + "," + Math.floor(oc[1] * s) + "," + Math.floor(oc[2] * s) + ")"]);
    }
  }
  function draw() {
    const B = basis(), t = frame, col = D.colours;
    ctx.fillStyle = col.background; ctx.fillRect(0, 0, D.width, D.height);
    const lo = D.ground[0], hi = D.ground[1], step = 0.25;
    const x0 = Math.floor(lo[0] / step) * step, z0 = Math.floor(lo[2] / step) * step;
    const nx = Math.ceil((hi[0] - x0) / step), nz = Math.ceil((hi[2] - z0) / step), x1 = x0 + nx * step, z1 = z0 + nz * step;
    const q = [[x0, z0], [x1, z0], [x1, z1], [x0, z1]].map(p => proj(B, p[0], 0, p[1]));
    ctx.fillStyle = col.ground; ctx.beginPath(); q.forEach((p, i) => i ? ctx.lineTo(p[0], p[1]) : ctx.moveTo(p[0], p[1])); ctx.fill();
    ctx.strokeStyle = col.grid; ctx.lineWidth = 1; ctx.beginPath();
    for (let i = 0; i <= nx; i++) { const a = proj(B, x0 + i * step, 0, z0), b = proj(B, x0 + i * step, 0, z1); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); }
    for (let k = 0; k <= nz; k++) { const a = proj(B, x0, 0, z0 + k * step), b = proj(B, x1, 0, z0 + k * step); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); }
    ctx.stroke();
    const prims = [];
    if (V) {
      const o = 9 * t, m = R.subarray(o, o + 9), tt = Tr.subarray(3 * t, 3 * t + 3);
      for (let i = 0; i < nv; i++) {
        const x = V[3 * i], y = V[3 * i + 1], z = V[3 * i + 2];
        world[3 * i] = m[0] * x + m[1] * y + m[2] * z + tt[0];
        world[3 * i + 1] = m[3] * x + m[4] * y + m[5] * z + tt[1];
        world[3 * i + 2] = m[6] * x + m[7] * y + m[8] * z + tt[2];
      }
      faces(B, world, F, col.object, prims);
    }
    if (BQ) {
      const nb = D.body.nv, o = t * nb * 3, lo = D.body.lo, st = D.body.step;
      for (let i = 0; i < 3 * nb; i++) bworld[i] = lo[i % 3] + st[i % 3] * BQ[o + i];
      faces(B, bworld, BF, D.body.colour, prims);
    }
    const jp = [];
    for (let j = 0; j < 52; j++) { const o = (t * 52 + j) * 3; jp.push(proj(B, J[o], J[o + 1], J[o + 2])); }
    const bw = Math.max(2, Math.round(D.height / 80)), fw = Math.max(1, Math.round(D.height / 220));
    if (!BQ) {  // a body's surface is drawn instead of the bones
      D.bones.forEach((bn, i) => prims.push([0.5 * (jp[bn[0]][2] + jp[bn[1]][2]) - 1e-3, 1, jp[bn[1]], jp[bn[0]], D.finger[i] ? fw : bw, D.boneColour[i]]));
      prims.push([jp[D.head][2], 2, jp[D.head], bw * 2.2, col.centre]);
    }
    if (C) for (let j = 0; j < 52; j++) if (C[t * 52 + j]) prims.push([jp[j][2] - 2e-3, 2, jp[j], bw * 0.9, col.contact]);
    prims.sort((p, q2) => q2[0] - p[0]);
    ctx.lineCap = "round";
    for (const p of prims) {
      if (p[1] === 0) { ctx.fillStyle = p[5]; ctx.strokeStyle = p[5]; ctx.lineWidth = 0.6; ctx.beginPath(); ctx.moveTo(p[2][0], p[2][1]); ctx.lineTo(p[3][0], p[3][1]); ctx.lineTo(p[4][0], p[4][1]); ctx.closePath(); ctx.fill(); ctx.stroke(); }
      else if (p[1] === 1) { ctx.strokeStyle = p[5]; ctx.lineWidth = p[4]; ctx.beginPath(); ctx.moveTo(p[2][0], p[2][1]); ctx.lineTo(p[3][0], p[3][1]); ctx.stroke(); }
      else { ctx.fillStyle = p[4]; ctx.beginPath(); ctx.arc(p[2][0], p[2][1], p[3], 0, 2 * Math.PI); ctx.fill(); }
    }
    label.textContent = "frame " + (t + 1) + " / " + D.T + " · " + (t / D.fps).toFixed(2) + " s";
    document.body.dataset.frame = String(t);
  }
  function setFrame(t) { frame = Math.max(0, Math.min(D.T - 1, Math.round(t))); slider.value = String(frame); draw(); }
  function setPlaying(p) { playing = p; playBtn.textContent = p ? "Pause" : "Play"; last = null; acc = 0; if (p) requestAnimationFrame(tick); }
  function tick(now) {
    if (!playing) return;
    if (last !== null) {
      acc += (now - last) / 1000 * D.fps * parseFloat(speed.value);
      const n = Math.floor(acc);
      if (n > 0) { acc -= n; setFrame((frame + n) % D.T); }
    }
    last = now; requestAnimationFrame(tick);
  }
  slider.addEventListener("input", () => setFrame(parseInt(slider.value, 10)));
  playBtn.addEventListener("click", () => setPlaying(!playing));
  document.addEventListener("keydown", e => {
    if (e.target === slider) return;
    if (e.code === "Space") { e.preventDefault(); setPlaying(!playing); }
    else if (e.key === "ArrowRight") setFrame(frame + 1); else if (e.key === "ArrowLeft") setFrame(frame - 1);
  });
  let drag = null;
  canvas.addEventListener("pointerdown", e => { drag = [e.clientX, e.clientY, az, el]; canvas.setPointerCapture(e.pointerId); });
  canvas.addEventListener("pointermove", e => { if (!drag) return; az = drag[2] - (e.clientX - drag[0]) * 0.01; el = Math.max(-0.2, Math.min(1.5, drag[3] + (e.clientY - drag[1]) * 0.01)); draw(); });
  canvas.addEventListener("pointerup", () => { drag = null; });
  canvas.addEventListener("wheel", e => { e.preventDefault(); dist *= Math.exp(e.deltaY * 0.001); draw(); }, { passive: false });
  window.hoiViewer = { setFrame, frame: () => frame, playing: () => playing, play: setPlaying, frames: D.T };
  setFrame(0);
  document.body.dataset.ready = "1";
})();
"""
