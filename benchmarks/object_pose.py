"""Where a model puts the object relative to the body, against the reference rows it sampled for.

For each generated row and its reference (the test row it was made for, ``provenance.generation``'s
``reference``), both are moved into their own body frame at one frame (the first, or ``--at`` a
fraction of the way through: root on the ground-plane origin, facing +z,
``light_model.frame.facing_transform``), and compared there: the angle between
the two object rotations (geodesic, degrees) and the distance between the two object positions
(metres). A text-conditioned sample need not repeat its reference, but where the data ties the
object's placement to the action (the demo's chairs stand facing the way the body faces when it
will sit, and turned the other way when it will be pushed), a model that has learnt the action puts
the object where the reference has it. A symmetric shape (a box turned half round, a bottle about
its axis) makes the angle large where nothing differs: the symmetric surface distance (ADD-S, the
mean distance from each posed surface point of the sample's object to the nearest of the
reference's) is zero for poses that differ by a symmetry and is the number to read for them.
Beside each category, the chance level: the same between every two distinct reference rows of it.

    python benchmarks/object_pose.py --reference out/demo --samples s-A [--samples s-B ...] [--within 45] [--at 0.5]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def body_frame_pose(joints: np.ndarray, obj_R: np.ndarray, obj_t: np.ndarray,
                    frame: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The object's pose at ``frame`` in the body's frame at that frame. joints (T, 52, 3), obj_R
    (T, 3, 3), obj_t (T, 3) (world). Returns R (3, 3), t (3,) with p_body = R_c (p - o)."""
    from light_model.frame import facing_transform

    joints, obj_R, obj_t = np.asarray(joints, np.float64), np.asarray(obj_R, np.float64), np.asarray(obj_t, np.float64)
    if joints.ndim != 3 or joints.shape[1:] != (52, 3):
        raise ValueError(f"joints: expected shape (T, 52, 3), got {joints.shape}")
    if obj_R.shape != (len(joints), 3, 3) or obj_t.shape != (len(joints), 3):
        raise ValueError(f"obj_R, obj_t: expected shapes ({len(joints)}, 3, 3) and ({len(joints)}, 3), "
                         f"got {obj_R.shape} and {obj_t.shape}")
    if not 0 <= frame < len(joints):
        raise ValueError(f"frame: {frame} outside the {len(joints)} frames")
    Rc, o = facing_transform(joints[frame])
    return Rc @ obj_R[frame], Rc @ (obj_t[frame] - o)


def rotation_angle(A: np.ndarray, B: np.ndarray) -> float:
    """The geodesic angle between rotations A and B (3, 3), in degrees (0-180)."""
    c = (np.trace(np.asarray(A, np.float64) @ np.asarray(B, np.float64).T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def symmetric_surface_distance(points_a: np.ndarray, pose_a: tuple[np.ndarray, np.ndarray],
                               points_b: np.ndarray, pose_b: tuple[np.ndarray, np.ndarray]) -> float:
    """ADD-S: the mean distance from each surface point of A, posed by ``pose_a`` (R (3, 3), t
    (3,)), to the nearest surface point of B posed by ``pose_b``; points (P, 3) in each object's
    own frame. Zero for two poses that differ by a symmetry of the shape."""
    from scipy.spatial import cKDTree

    Ra, ta = pose_a
    Rb, tb = pose_b
    a = np.asarray(points_a, np.float64) @ np.asarray(Ra).T + ta
    b = np.asarray(points_b, np.float64) @ np.asarray(Rb).T + tb
    return float(cKDTree(b).query(a)[0].mean())


def compare(samples: list[str], reference: str, at: float = 0.0) -> tuple[dict[str, list[tuple[float, float, float]]],
                                                          dict[str, list[tuple[float, float, float]]]]:
    """Per object category: (rotation angle in degrees, position distance in metres, ADD-S in
    metres) of each generated row against its reference, both in their own body frame at the
    frame ``at`` of the way through (0: the first, 1: the last of the frames both have; 512
    surface points of each object); and the same
    between every two distinct reference rows of a category that the samples name, at the same
    frame of the frames sampled for both, the first row's object posed by both (the chance level:
    another motion's placement of the same shape)."""
    import pyarrow as pa

    from light_model.evaluate.motions import open_dataset
    from pipeline.records import objects_from_table, records_from_table

    def records(location: str, what: str):
        ds = open_dataset(location, what)
        for batch in ds.iter_batches("sequences", batch_size=64):
            yield from records_from_table(pa.Table.from_batches([batch]))

    def surfaces(location: str, what: str) -> dict[str, np.ndarray]:
        return {o.object_id: o.surface_points[:512]
                for o in objects_from_table(open_dataset(location, what).read("objects"))}

    if not 0.0 <= at <= 1.0:
        raise ValueError(f"--at: a fraction of the frames in [0, 1], got {at}")
    points = surfaces(reference, "--reference")
    rows, category, shape = {}, {}, {}
    for r in records(reference, "--reference"):
        rows[r.sequence_id] = r
        category[r.sequence_id], shape[r.sequence_id] = r.object_category, r.object_id

    def posed(r, frames: int):
        return body_frame_pose(r.joints, r.obj_R, r.obj_t, int(round(at * (frames - 1))))

    out: dict[str, list[tuple[float, float, float]]] = {}
    sampled: dict[str, int] = {}  # reference row -> the frames its samples have
    for location in samples:
        own = surfaces(location, "--samples")
        for r in records(location, "--samples"):
            g = json.loads(r.provenance.generation or "{}")
            if r.provenance.kind != "generated" or g.get("reference") not in rows:
                raise ValueError(f"--samples {location}: row {r.sequence_id} is not a sample of a --reference row "
                                 f"(reference {g.get('reference')!r})")
            key = g["reference"]
            if r.object_id not in own or shape[key] not in points:
                raise ValueError(f"--samples {location}: row {r.sequence_id}: object {r.object_id!r} or its reference's "
                                 f"{shape[key]!r} is not in the objects table")
            n = min(r.num_frames, rows[key].num_frames)
            (R, t), (Rr, tr) = posed(r, n), posed(rows[key], n)
            sampled[key] = min(sampled.get(key, n), n)
            adds = symmetric_surface_distance(own[r.object_id], (R, t), points[shape[key]], (Rr, tr))
            out.setdefault(r.object_category, []).append((rotation_angle(R, Rr), float(np.linalg.norm(t - tr)), adds))
    chance: dict[str, list[tuple[float, float, float]]] = {}
    for a in sorted(sampled):
        for b in sorted(sampled):
            if a != b and category[a] == category[b]:
                n = min(sampled[a], sampled[b])
                (Ra, ta), (Rb, tb) = posed(rows[a], n), posed(rows[b], n)
                adds = symmetric_surface_distance(points[shape[a]], (Ra, ta), points[shape[a]], (Rb, tb))
                chance.setdefault(category[a], []).append((rotation_angle(Ra, Rb), float(np.linalg.norm(ta - tb)), adds))
    return out, chance


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reference", required=True, help="the dataset whose test rows were sampled")
    ap.add_argument("--samples", action="append", required=True, help="a samples folder (repeat to pool)")
    ap.add_argument("--within", type=float, default=45.0, help="degrees counted as the reference's rotation")
    ap.add_argument("--at", type=float, default=0.0,
                    help="where in the window to compare, a fraction of the frames (0: the first frame, 1: the last)")
    args = ap.parse_args()
    try:
        by, chance = compare(args.samples, args.reference, args.at)
    except ValueError as exc:
        raise SystemExit(f"error: {exc}") from None
    if not by:
        raise SystemExit("error: --samples: no rows")
    w = f"{args.within:g}"
    print(f"| category | rows | rotation within {w} deg | median rotation error (deg) | median position error (m) | "
          f"median ADD-S (m) | chance: within {w} deg, median deg, m, ADD-S m |")
    print("|---|---|---|---|---|---|---|")
    every = [x for v in by.values() for x in v]
    every_chance = [x for v in chance.values() for x in v]
    for name, v, c in [*((k, by[k], chance.get(k, [])) for k in sorted(by)), ("all", every, every_chance)]:
        a, b = np.array(v), np.array(c).reshape(-1, 3)
        base = (f"{np.mean(b[:, 0] < args.within):.2f}, {np.median(b[:, 0]):.0f}, {np.median(b[:, 1]):.2f}, "
                f"{np.median(b[:, 2]):.2f}" if len(b) else "one reference")
        print(f"| {name} | {len(a)} | {np.mean(a[:, 0] < args.within):.2f} | {np.median(a[:, 0]):.0f} | "
              f"{np.median(a[:, 1]):.2f} | {np.median(a[:, 2]):.2f} | {base} |")


if __name__ == "__main__":
    main()
