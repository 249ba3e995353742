"""Pictures of HOI frames without a GPU or an OpenGL context: a fixed perspective camera and a
painter's-algorithm rasteriser (Pillow) drawing the ground, the object mesh (flat-shaded,
back faces culled), the skeleton's bones (body and fingers) and the joints in contact.

The same camera model and drawing order are used by the interactive viewer's JavaScript
(:mod:`pipeline.viewer`), so a report's keyframes and the viewer look alike.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .skeleton import BONES, JOINT_NAMES

# colours (RGB 0-255)
BACKGROUND = (250, 250, 248)
GROUND = (232, 232, 226)
GRID = (205, 205, 198)
OBJECT = (214, 140, 64)
BODY = (150, 165, 196)
LEFT, RIGHT, CENTRE = (52, 102, 190), (196, 58, 58), (70, 70, 78)
CONTACT = (30, 170, 70)
LIGHT = np.array([0.35, 0.85, 0.4]) / np.linalg.norm([0.35, 0.85, 0.4])


def bone_colours() -> list[tuple[tuple[int, int, int], bool]]:
    """(colour, is_finger) per bone of :data:`pipeline.skeleton.BONES`."""
    out = []
    for child, _ in BONES:
        name = JOINT_NAMES[child]
        colour = LEFT if name.startswith("left") else RIGHT if name.startswith("right") else CENTRE
        out.append((colour, child >= 22))
    return out


_BONE_STYLE = bone_colours()


@dataclass(frozen=True)
class Camera:
    """A pinhole camera looking from ``eye`` at ``target`` with y up; ``fov`` is the vertical field
    of view in degrees; images are ``width`` x ``height`` pixels."""

    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    fov: float
    width: int
    height: int

    def basis(self) -> np.ndarray:
        """(3, 3) rows right, up, forward (world directions)."""
        return self._basis

    @cached_property
    def _basis(self) -> np.ndarray:
        eye, target = np.asarray(self.eye, float), np.asarray(self.target, float)
        f = target - eye
        f /= np.linalg.norm(f)
        r = np.cross(f, [0.0, 1.0, 0.0])
        r /= max(np.linalg.norm(r), 1e-12)
        b = np.stack([r, np.cross(r, f), f])
        b.setflags(write=False)
        return b

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """points (..., 3) world -> (pixels (..., 2), depth (...)); depth is along the view axis."""
        cam = (np.asarray(points, float) - np.asarray(self.eye)) @ self.basis().T
        depth = np.maximum(cam[..., 2], 1e-3)
        focal = 0.5 * self.height / np.tan(np.radians(self.fov) / 2)
        px = np.stack([0.5 * self.width + focal * cam[..., 0] / depth,
                       0.5 * self.height - focal * cam[..., 1] / depth], -1)
        return px, cam[..., 2]

    def scaled(self, s: int) -> "Camera":
        return Camera(self.eye, self.target, self.fov, self.width * s, self.height * s)

    def to_dict(self) -> dict:
        return {"eye": list(self.eye), "target": list(self.target), "fov": self.fov,
                "width": self.width, "height": self.height}


def fit_camera(points: np.ndarray, width: int = 320, height: int = 240, azimuth: float = 35.0,
               elevation: float = 22.0, fov: float = 35.0, margin: float = 1.08, min_radius: float = 0.25) -> Camera:
    """A camera that sees every one of ``points`` (P, 3), from ``azimuth`` degrees about y
    (0 = looking along -z from +z) and ``elevation`` degrees above the horizon; it frames at
    least a sphere of ``min_radius`` metres (so a near-still scene is not blown up)."""
    pts = np.asarray(points, float).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(1)]
    if len(pts) == 0:
        raise ValueError("points: nothing finite to frame")
    lo, hi = pts.min(0), pts.max(0)
    centre = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, min_radius)
    a, e = np.radians(azimuth), np.radians(elevation)
    direction = np.array([np.cos(e) * np.sin(a), np.sin(e), np.cos(e) * np.cos(a)])
    half = np.radians(fov) / 2
    half = min(half, np.arctan(np.tan(half) * width / height))  # the narrower side must hold the sphere
    dist = margin * radius / np.sin(half)
    return Camera(tuple(centre + dist * direction), tuple(centre), fov, width, height)


@dataclass
class Scene:
    """One frame: joints (52, 3) world (None: no person), contacts (52,) bool or None, object
    vertices (V, 3) in world coordinates with faces (F, 3), and the body's surface (vertices
    (V', 3) world, faces (F', 3)) when there is one: it is drawn instead of the bones."""

    joints: np.ndarray | None
    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None
    contacts: np.ndarray | None = None
    body_vertices: np.ndarray | None = None
    body_faces: np.ndarray | None = None


def scene_points(scenes: list[Scene], max_vertices: int = 500) -> np.ndarray:
    """Points that bound ``scenes`` (for :func:`fit_camera`), the ground footprint included."""
    parts = []
    for s in scenes:
        if s.joints is not None:
            parts.append(np.asarray(s.joints, float).reshape(-1, 3))
        for verts in (s.vertices, s.body_vertices):
            if verts is not None and len(verts):
                v = np.asarray(verts, float)
                parts.append(v[:: max(1, len(v) // max_vertices)])
    pts = np.concatenate(parts)
    ground = pts.copy()
    ground[:, 1] = 0.0
    return np.concatenate([pts, ground])


def _grid(camera: Camera, extent: tuple[np.ndarray, np.ndarray], step: float = 0.25):
    lo, hi = extent
    xs = np.arange(np.floor(lo[0] / step) * step, hi[0] + step, step)
    zs = np.arange(np.floor(lo[2] / step) * step, hi[2] + step, step)
    quad = np.array([[xs[0], 0, zs[0]], [xs[-1], 0, zs[0]], [xs[-1], 0, zs[-1]], [xs[0], 0, zs[-1]]])
    lines = [((x, 0, zs[0]), (x, 0, zs[-1])) for x in xs] + [((xs[0], 0, z), (xs[-1], 0, z)) for z in zs]
    ends = camera.project(np.array(lines, float).reshape(-1, 2, 3))[0]  # every segment in one call
    return camera.project(quad)[0], list(ends)


def render(scene: Scene, camera: Camera, supersample: int = 2, ground_extent=None):
    """The frame as a Pillow RGB image of the camera's size.

    ground_extent: ((3,), (3,)) world box whose xz footprint the ground grid covers; by default
    the scene's own footprint plus 0.5 m."""
    from PIL import Image, ImageDraw

    s = max(1, int(supersample))
    cam = camera.scaled(s)
    img = Image.new("RGB", (cam.width, cam.height), BACKGROUND)
    draw = ImageDraw.Draw(img)
    if scene.joints is not None and np.shape(scene.joints) != (52, 3):
        raise ValueError(f"scene.joints: expected shape (52, 3), got {np.shape(scene.joints)}")
    if ground_extent is None:
        pts = scene_points([scene])
        ground_extent = (pts.min(0) - 0.5, pts.max(0) + 0.5)
    quad, lines = _grid(cam, ground_extent)
    draw.polygon([tuple(p) for p in quad], fill=GROUND)
    for seg in lines:
        draw.line([tuple(p) for p in seg], fill=GRID, width=max(1, s))

    prims: list[tuple[float, int, object]] = []  # (depth, kind, payload)
    if scene.vertices is not None and scene.faces is not None and len(scene.faces):
        prims.extend(_mesh_prims(cam, scene.vertices, scene.faces, OBJECT))
    body = scene.body_vertices is not None and scene.body_faces is not None and len(scene.body_faces)
    if body:
        prims.extend(_mesh_prims(cam, scene.body_vertices, scene.body_faces, BODY))
    if scene.joints is not None:
        prims.extend(_skeleton_prims(cam, np.asarray(scene.joints, float), scene.contacts, bones=not body))
    prims.sort(key=lambda p: -p[0])
    for _, kind, payload in prims:
        if kind == 0:
            draw.polygon(payload[0], fill=payload[1])
        elif kind == 1:
            draw.line(payload[0], fill=payload[1], width=payload[2])
        else:
            (x, y), r, c = payload
            draw.ellipse([x - r, y - r, x + r, y + r], fill=c)
    if s > 1:
        img = img.resize((camera.width, camera.height), Image.BOX)  # the mean of each s x s block
    return img


def _mesh_prims(cam: Camera, vertices: np.ndarray, faces: np.ndarray, colour) -> list:
    """Flat-shaded front faces of a mesh (world vertices (V, 3), faces (F, 3)) as polygons."""
    v = np.asarray(vertices, float)
    f = np.asarray(faces, np.int64)
    tri = v[f]  # (F, 3, 3)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    centroid = tri.mean(1)
    front = np.einsum("fk,fk->f", n, centroid - np.asarray(cam.eye)) < 0
    px, depth = cam.project(tri[front])
    shade = 0.38 + 0.62 * np.clip(n[front] @ LIGHT, 0, 1)
    colours = (np.asarray(colour)[None] * shade[:, None]).astype(int)
    # plain Python values in one conversion each (Pillow takes flat [x0, y0, x1, ...] lists)
    return [(d, 0, (poly, tuple(c))) for d, poly, c in zip(depth.mean(1).tolist(), px.reshape(-1, 6).tolist(),
                                                           colours.tolist())]


def _skeleton_prims(cam: Camera, joints: np.ndarray, contacts: np.ndarray | None, bones: bool = True) -> list:
    """Bones and the head (unless ``bones`` is False: a body surface is drawn instead), and the
    joints in contact as green dots."""
    prims: list = []
    jpx, jdepth = cam.project(joints)
    body_w, finger_w = max(2, round(cam.height / 80)), max(1, round(cam.height / 220))
    if bones:
        for (child, parent), (colour, finger) in zip(BONES, _BONE_STYLE):
            d = 0.5 * (jdepth[child] + jdepth[parent]) - 1e-3  # bones just in front of a touching face
            prims.append((float(d), 1, ([tuple(jpx[parent]), tuple(jpx[child])], colour, finger_w if finger else body_w)))
        head = JOINT_NAMES.index("head")
        prims.append((float(jdepth[head]), 2, (tuple(jpx[head]), body_w * 2.2, CENTRE)))
    if contacts is not None:
        for j in np.flatnonzero(np.asarray(contacts, bool)):
            prims.append((float(jdepth[j]) - 2e-3, 2, (tuple(jpx[j]), body_w * 0.9, CONTACT)))
    return prims


def grid_image(images: list[list], gap: int = 4):
    """Rows of equally sized Pillow images pasted into one picture (rows may differ in length)."""
    from PIL import Image

    w, h = images[0][0].size
    cols = max(len(r) for r in images)
    out = Image.new("RGB", (cols * w + (cols - 1) * gap, len(images) * h + (len(images) - 1) * gap), (255, 255, 255))
    for i, row in enumerate(images):
        for j, im in enumerate(row):
            out.paste(im, (j * (w + gap), i * (h + gap)))
    return out


def png_bytes(image, colours: int | None = 64) -> bytes:
    """PNG file bytes of a Pillow image; ``colours`` quantises to a palette (about 4x smaller for
    these flat-shaded pictures), None keeps full colour."""
    buf = io.BytesIO()
    (image.quantize(colors=colours, method=2) if colours else image).save(buf, format="PNG", optimize=True)
    return buf.getvalue()


def world_vertices(vertices: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Mesh vertices (V, 3) posed by R (3, 3), t (3,): world = R p + t."""
    return np.asarray(vertices, float) @ np.asarray(R, float).T + np.asarray(t, float)
