"""Procedural, categorised object library (the embedded default data).

Each category is a parametric family built from parts (rounded boxes, tapered cylinders, surfaces of
revolution, handle rings) united into one watertight solid with manifold3d, at real-world scale, in a
mesh frame with y up, the footprint centred on x = z = 0 and the lowest point on y = 0.

Every surface sample carries a parametric coordinate ``(part, u, v, w)``: the index of the part it
lies on, and its position in that part's own frame scaled to [-1, 1]^3. Parts play the same role in
every instance of a category (part 0 of a chair is always its seat), so two instances' samples with
nearby parametric coordinates are corresponding points -- the ground truth the correspondence
network is measured against.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from ..rotation import Z_UP_TO_Y_UP, rotation_about_axis

CATEGORIES = ("box", "chair", "table", "stool", "bottle", "mug")


@dataclass
class Part:
    """One primitive: its closed mesh and the frame its parametric coordinates live in."""

    vertices: np.ndarray  # (V, 3)
    faces: np.ndarray  # (F, 3)
    center: np.ndarray  # (3,)
    rotation: np.ndarray  # (3, 3) part frame -> mesh frame
    half: np.ndarray  # (3,) half-extents in the part frame

    def moved(self, R: np.ndarray, t: np.ndarray) -> "Part":
        return Part(self.vertices @ R.T + t, self.faces, R @ self.center + t, R @ self.rotation, self.half)


@dataclass
class ShapeInstance:
    """A generated object: the united mesh, its parts, generator parameters and the numbers the
    motion generator needs to interact with it (``affordance``, metres, mesh frame)."""

    category: str
    name: str
    vertices: np.ndarray
    faces: np.ndarray
    parts: list[Part]
    params: dict
    affordance: dict = field(default_factory=dict)

    def params_json(self) -> str:
        return json.dumps({"category": self.category, **self.params}, sort_keys=True)


# --------------------------------------------------------------------------- primitives


def _grid_box_faces(breaks: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Closed box surface whose grid lines lie at ``breaks[axis]`` (sorted, first/last = faces)."""
    verts, faces = [], []
    for a in range(3):
        b, c = (a + 1) % 3, (a + 2) % 3
        for sign in (-1, 1):
            gb, gc = np.meshgrid(breaks[b], breaks[c], indexing="ij")
            v = np.zeros(gb.shape + (3,))
            v[..., a] = breaks[a][-1] if sign > 0 else breaks[a][0]
            v[..., b], v[..., c] = gb, gc
            nb, nc = gb.shape
            idx = np.arange(nb * nc).reshape(nb, nc) + sum(len(x) for x in verts)
            i00, i10, i11, i01 = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
            t1 = np.stack([i00, i10, i11], -1).reshape(-1, 3)
            t2 = np.stack([i00, i11, i01], -1).reshape(-1, 3)
            tri = np.concatenate([t1, t2])
            faces.append(tri if sign > 0 else tri[:, ::-1])
            verts.append(v.reshape(-1, 3))
    return np.concatenate(verts), np.concatenate(faces)


def rounded_box(half: np.ndarray, radius: float, arc_steps: int = 4) -> Part:
    """Box of half-extents ``half`` (3,) centred at 0 with edges and corners rounded by ``radius``."""
    import trimesh

    half = np.asarray(half, dtype=np.float64)
    r = float(np.clip(radius, 0.0, 0.95 * half.min()))
    breaks = []
    for e in half:
        if r > 1e-6:
            band = e - r + r * np.tan(np.linspace(0, np.pi / 4, arc_steps + 1))[1:]
            breaks.append(np.concatenate([-band[::-1], [-(e - r), e - r], band]))
        else:
            breaks.append(np.array([-e, e]))
    v, f = _grid_box_faces(breaks)
    mesh = trimesh.Trimesh(v, f, process=True)  # merges the shared edge vertices
    v = np.asarray(mesh.vertices)
    if r > 1e-6:
        core = np.clip(v, -(half - r), half - r)
        d = v - core
        n = np.linalg.norm(d, axis=1, keepdims=True)
        v = core + d / np.maximum(n, 1e-12) * r
    return Part(v, np.asarray(mesh.faces), np.zeros(3), np.eye(3), half)


def revolved(profile: np.ndarray, sections: int = 40) -> Part:
    """Surface of revolution about the y axis. ``profile`` (K, 2) of (radius, height) from the
    bottom centre (radius 0) to the top centre (radius 0)."""
    import trimesh

    prof = np.asarray(profile, dtype=np.float64)
    mesh = trimesh.creation.revolve(prof, sections=sections)
    v = np.asarray(mesh.vertices) @ Z_UP_TO_Y_UP.T  # revolve's z axis becomes y
    lo, hi = prof[:, 1].min(), prof[:, 1].max()
    rmax = prof[:, 0].max()
    return Part(v, np.asarray(mesh.faces), np.array([0.0, (lo + hi) / 2, 0.0]), np.eye(3),
                np.array([rmax, (hi - lo) / 2, rmax]))


def tapered_leg(top: np.ndarray, bottom: np.ndarray, r_top: float, r_bottom: float, square: bool) -> Part:
    """A leg from ``top`` to ``bottom`` (points (3,)): a frustum, square or round in section."""
    top, bottom = np.asarray(top, float), np.asarray(bottom, float)
    axis = top - bottom
    length = float(np.linalg.norm(axis))
    if square:
        part = rounded_box(np.array([r_top, length / 2, r_top]), 0.15 * r_top, arc_steps=2)
        # taper: shrink the bottom
        y = part.vertices[:, 1]
        s = np.interp(y, [-length / 2, length / 2], [r_bottom / r_top, 1.0])
        part.vertices[:, [0, 2]] *= s[:, None]
        part.half = np.array([r_top, length / 2, r_top])
    else:
        part = revolved(np.array([[0, -length / 2], [r_bottom, -length / 2], [r_top, length / 2],
                                  [0, length / 2]]), sections=16)
    up = np.array([0.0, 1.0, 0.0])
    d = axis / length
    cross = np.cross(up, d)
    angle = float(np.arctan2(np.linalg.norm(cross), d @ up))
    R = rotation_about_axis(cross if np.linalg.norm(cross) > 1e-9 else np.array([1.0, 0, 0]), angle)
    return part.moved(R, (top + bottom) / 2)


def handle_ring(center: np.ndarray, radius_y: float, radius_x: float, tube: float) -> Part:
    """A ring (torus scaled to an ellipse) in the x-y plane around ``center``."""
    import trimesh

    mesh = trimesh.creation.torus(1.0, tube / max(radius_x, radius_y), major_sections=32, minor_sections=12)
    v = np.asarray(mesh.vertices) * np.array([radius_x, radius_y, max(radius_x, radius_y)])
    half = np.array([radius_x + tube, radius_y + tube, tube])
    return Part(v + center, np.asarray(mesh.faces), np.asarray(center, float), np.eye(3), half)


def _mesh(part: Part):
    import trimesh

    return trimesh.Trimesh(part.vertices, part.faces, process=True)


def unite(parts: list[Part], subtract: list[Part] = ()):
    """Boolean union of the parts (minus ``subtract``) as one watertight trimesh."""
    import trimesh

    meshes = [_mesh(p) for p in parts]
    out = meshes[0] if len(meshes) == 1 else trimesh.boolean.union(meshes, engine="manifold")
    for s in subtract:
        out = trimesh.boolean.difference([out, _mesh(s)], engine="manifold")
    return out


# --------------------------------------------------------------------------- families


def _legs(rng, corners_xz, top_y, splay_deg, r_top, taper, square) -> list[Part]:
    legs = []
    for x, z in corners_xz:
        out = np.array([x, 0.0, z]) / max(np.hypot(x, z), 1e-9)
        spread = np.tan(np.radians(splay_deg)) * top_y
        bottom = np.array([x, 0.0, z]) + out * spread
        legs.append(tapered_leg(np.array([x, top_y, z]), bottom, r_top, r_top * taper, square))
    return legs


def make_box(rng: np.random.Generator) -> tuple[list[Part], list[Part], dict]:
    # axes ordered by size (x wide, z deep, y low), so that one canonical frame fits the family
    hx = rng.uniform(0.14, 0.32)
    half = np.array([hx, hx * rng.uniform(0.35, 0.62), hx * rng.uniform(0.7, 0.95)])
    radius = float(rng.uniform(0.01, 0.35)) * half.min()
    part = rounded_box(half, radius).moved(np.eye(3), np.array([0.0, half[1], 0.0]))
    p = {"half_extents": half.round(4).tolist(), "edge_radius": round(radius, 4)}
    aff = {"half": half, "height": 2 * half[1]}
    return [part], [], {"params": p, "affordance": aff}


def make_chair(rng: np.random.Generator):
    seat_h = rng.uniform(0.42, 0.50)
    half = np.array([rng.uniform(0.20, 0.27), rng.uniform(0.018, 0.035), rng.uniform(0.20, 0.26)])
    seat = rounded_box(half, rng.uniform(0.2, 0.9) * half[1]).moved(np.eye(3), np.array([0, seat_h - half[1], 0]))
    square = bool(rng.uniform() < 0.5)
    r_leg = rng.uniform(0.014, 0.028)
    inset = r_leg + rng.uniform(0.0, 0.03)
    corners = [(s * (half[0] - inset), t * (half[2] - inset)) for t in (1, -1) for s in (1, -1)]
    legs = _legs(rng, corners, seat_h - 2 * half[1] + 0.005, rng.uniform(0, 6), r_leg,
                 rng.uniform(0.6, 1.0), square)
    back_h = rng.uniform(0.30, 0.48)
    back_half = np.array([half[0] * rng.uniform(0.8, 1.0), back_h / 2, rng.uniform(0.012, 0.025)])
    tilt = np.radians(rng.uniform(0, 12))
    back = rounded_box(back_half, rng.uniform(0.3, 0.9) * back_half[2])
    R = rotation_about_axis(np.array([1.0, 0, 0]), -tilt)  # lean back (towards -z)
    base = np.array([0, seat_h - 0.005, -half[2] + back_half[2]])
    back = back.moved(R, base + R @ np.array([0, back_h / 2, 0]))
    p = {"seat_height": round(seat_h, 4), "seat_half": half.round(4).tolist(), "leg_radius": round(r_leg, 4),
         "square_legs": square, "back_height": round(back_h, 4), "back_tilt_deg": round(np.degrees(tilt), 2)}
    # the chair faces +z: one sits with the back towards -z
    aff = {"seat_top": seat_h, "seat_half": half, "front_z": half[2]}
    return [seat] + legs + [back], [], {"params": p, "affordance": aff}


def make_table(rng: np.random.Generator):
    """Rectangular tops only: a round top has no parametric correspondence with a rectangular one
    that a geometric map could honour (normalised coordinates send a disc's rim into a
    rectangle's interior), so the two would make an ill-posed ground truth within one family."""
    height = rng.uniform(0.66, 0.78)
    thick = rng.uniform(0.012, 0.025)
    hx = rng.uniform(0.35, 0.70)
    half = np.array([hx, thick, hx * rng.uniform(0.45, 0.8)])  # longer along x
    top = rounded_box(half, rng.uniform(0.3, 0.9) * thick).moved(np.eye(3), np.array([0, height - thick, 0]))
    r_leg = rng.uniform(0.02, 0.04)
    inset = r_leg + rng.uniform(0.02, 0.08)
    corners = [(s * (half[0] - inset), t * (half[2] - inset)) for t in (1, -1) for s in (1, -1)]
    legs = _legs(rng, corners, height - 2 * thick + 0.005, rng.uniform(0, 3), r_leg,
                 rng.uniform(0.7, 1.0), bool(rng.uniform() < 0.6))
    p = {"height": round(height, 4), "top_half": half.round(4).tolist(), "leg_radius": round(r_leg, 4)}
    aff = {"top": height, "top_half": half}
    return [top] + legs, [], {"params": p, "affordance": aff}


def make_stool(rng: np.random.Generator):
    height = rng.uniform(0.42, 0.72)
    thick = rng.uniform(0.02, 0.035)
    round_seat = bool(rng.uniform() < 0.6)
    if round_seat:
        r = rng.uniform(0.15, 0.21)
        seat = revolved(np.array([[0, -thick], [r, -thick], [r * 1.0, thick * 0.6], [r * 0.95, thick], [0, thick]]),
                        sections=40)
        seat = seat.moved(np.eye(3), np.array([0, height - thick, 0]) - seat.center)
        half = np.array([r, thick, r])
        hx = hz = r / np.sqrt(2)
    else:
        side = rng.uniform(0.14, 0.20)
        half = np.array([side, thick, side])  # square
        seat = rounded_box(half, rng.uniform(0.3, 0.9) * thick).moved(np.eye(3), np.array([0, height - thick, 0]))
        hx, hz = half[0], half[2]
    r_leg = rng.uniform(0.013, 0.024)
    inset = r_leg + rng.uniform(0.0, 0.02)
    corners = [(s * (hx - inset), t * (hz - inset)) for t in (1, -1) for s in (1, -1)]
    legs = _legs(rng, corners, height - 2 * thick + 0.005, rng.uniform(3, 12), r_leg,
                 rng.uniform(0.6, 1.0), bool(rng.uniform() < 0.4))
    p = {"height": round(height, 4), "seat_half": half.round(4).tolist(), "round_seat": round_seat,
         "leg_radius": round(r_leg, 4)}
    aff = {"seat_top": height, "seat_half": half, "front_z": half[2]}
    return [seat] + legs, [], {"params": p, "affordance": aff}


def make_bottle(rng: np.random.Generator):
    r = rng.uniform(0.028, 0.045)
    body = rng.uniform(0.12, 0.22)
    shoulder = rng.uniform(0.02, 0.06)
    neck_r = r * rng.uniform(0.3, 0.5)
    neck = rng.uniform(0.02, 0.06)
    base_round = rng.uniform(0.002, 0.008)
    k = np.linspace(0, 1, 6)
    sh_r = neck_r + (r - neck_r) * np.cos(k * np.pi / 2)
    sh_y = body + shoulder * np.sin(k * np.pi / 2)
    profile = np.concatenate([
        [[0, 0], [r - base_round, 0], [r, base_round]],
        np.stack([sh_r, sh_y], 1),
        [[neck_r, body + shoulder + neck], [neck_r * 1.1, body + shoulder + neck],
         [neck_r * 1.1, body + shoulder + neck + 0.015], [0, body + shoulder + neck + 0.015]],
    ])
    part = revolved(profile, sections=40)
    total = float(profile[:, 1].max())
    p = {"radius": round(r, 4), "body_height": round(body, 4), "neck_radius": round(neck_r, 4),
         "height": round(total, 4)}
    aff = {"radius": r, "height": total, "grip_y": body * 0.55, "mouth_y": total}
    return [part], [], {"params": p, "affordance": aff}


def make_mug(rng: np.random.Generator):
    r = rng.uniform(0.035, 0.05)
    h = rng.uniform(0.08, 0.12)
    wall = rng.uniform(0.004, 0.007)
    bottom = rng.uniform(0.006, 0.012)
    flare = rng.uniform(1.0, 1.12)
    rt = r * flare
    body = revolved(np.array([[0, 0], [r, 0], [rt, h], [rt - wall, h], [r - wall, bottom], [0, bottom]]),
                    sections=40)
    ry = h * rng.uniform(0.28, 0.4)
    rx = rng.uniform(0.018, 0.03)
    tube = rng.uniform(0.005, 0.008)
    c = np.array([(r + rt) / 2, h / 2, 0.0])
    handle = handle_ring(c, ry, rx, tube)
    cavity = revolved(np.array([[0, bottom], [r - wall, bottom], [rt - wall, h + 0.01], [0, h + 0.01]]), sections=40)
    p = {"radius": round(r, 4), "height": round(h, 4), "wall": round(wall, 4), "handle_rx": round(rx, 4),
         "handle_ry": round(ry, 4), "flare": round(flare, 3)}
    aff = {"radius": (r + rt) / 2, "height": h, "grip_y": h * 0.5, "mouth_y": h, "handle_x": +1.0}
    return [body, handle], [cavity], {"params": p, "affordance": aff}


FAMILIES = {"box": make_box, "chair": make_chair, "table": make_table, "stool": make_stool,
            "bottle": make_bottle, "mug": make_mug}


def _param_samples(parts: list[Part], mesh, count: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Area-uniform samples of the united surface, each with its part's parametric coordinate."""
    import open3d as o3d
    import trimesh

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    areas = np.array([trimesh.Trimesh(p.vertices, p.faces, process=False).area for p in parts])
    rng = np.random.default_rng(seed)
    pts, nrm, par = [], [], []
    have, oversample = 0, 2.0
    while have < count:
        n_part = rng.multinomial(int(count * oversample), areas / areas.sum())
        for i, (part, n) in enumerate(zip(parts, n_part)):
            if n == 0:
                continue
            m = trimesh.Trimesh(part.vertices, part.faces, process=False)
            p, fidx = trimesh.sample.sample_surface(m, int(n), seed=int(rng.integers(2**31)))
            d = scene.compute_distance(o3d.core.Tensor(p.astype(np.float32)), nthreads=1).numpy()
            keep = d < 2e-4  # on the united surface, not buried inside another part
            local = (p[keep] - part.center) @ part.rotation / part.half
            pts.append(p[keep])
            nrm.append(m.face_normals[fidx[keep]])
            par.append(np.concatenate([np.full((keep.sum(), 1), float(i)), local], 1))
            have += int(keep.sum())
        oversample *= 1.5
    pts, nrm, par = (np.concatenate(x) for x in (pts, nrm, par))
    order = rng.permutation(len(pts))[:count]
    return pts[order], nrm[order], par[order]


def generate_instance(category: str, index: int, seed: int, num_samples: int = 4096) -> tuple[ShapeInstance, tuple]:
    """The ``index``-th instance of ``category`` for library ``seed``.

    Returns the instance and its surface samples (points (P, 3), normals (P, 3), params (P, 4)).
    Deterministic in (category, index, seed).
    """
    if category not in FAMILIES:
        raise ValueError(f"category: unknown {category!r}; expected one of {list(CATEGORIES)}")
    ss = np.random.SeedSequence([seed, CATEGORIES.index(category), index])
    rng = np.random.default_rng(ss)
    parts, subtract, extra = FAMILIES[category](rng)
    mesh = unite(parts, subtract)
    # lowest point on the ground
    shift = np.array([0.0, -float(mesh.vertices[:, 1].min()), 0.0])
    mesh.apply_translation(shift)
    parts = [p.moved(np.eye(3), shift) for p in parts]
    if not mesh.is_watertight or mesh.body_count != 1:
        raise RuntimeError(f"generated {category} #{index} is not one watertight solid")
    samples = _param_samples(parts, mesh, num_samples, int(rng.integers(2**31)))
    name = f"{category}_{index:03d}" if seed == 0 else f"{category}_{index:03d}_s{seed}"
    inst = ShapeInstance(category, name, np.asarray(mesh.vertices), np.asarray(mesh.faces),
                         parts, extra["params"], extra["affordance"])
    return inst, samples
