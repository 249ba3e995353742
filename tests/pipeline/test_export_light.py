"""The LIGHT layout read back by a reader written here from the README's table (not by the
exporter's code): every key's shape and dtype, and a value of each recomputed from our rows."""

import numpy as np
import pytest

from pipeline.export import export_dataset
from pipeline.export.light import MAX_FRAMES, LightWriter, windows
from pipeline.objects import signed_distance
from pipeline.records import objects_from_table, records_from_table
from pipeline.shards.dataset import Dataset

TABLE = {  # key: (shape with T for the frames, dtype kind)
    "motion": (("T", 195), "f"), "length": ((), "i"), "text": (("K",), "O"), "seq_name": ((), "U"),
    "obj_points": ((340, 3), "f"), "object_cids": (("T", 52), "i"), "contact_ids": (("T", 52), "f"),
    "dist": (("T", 52), "f"), "foot_contact": (("T", 4), "f"), "obj_bps": ((1024, 3), "f"),
    "bps_normalize": ((3073,), "f"), "beta": ((13,), "f"),
}


def rows_to_matrix(six: np.ndarray) -> np.ndarray:
    """LIGHT's 6D: the first two rows of R; the third row is their cross product."""
    r0 = six[:, :3] / np.linalg.norm(six[:, :3], axis=1, keepdims=True)
    r1 = six[:, 3:] - (six[:, 3:] * r0).sum(1, keepdims=True) * r0
    r1 /= np.linalg.norm(r1, axis=1, keepdims=True)
    return np.stack([r0, r1, np.cross(r0, r1)], axis=1)


@pytest.fixture(scope="module")
def exported(augmented_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("light") / "InterAct"
    location = str(augmented_dataset / "out")
    manifest = export_dataset(location, "light", out)
    ds = Dataset.open(location)
    return out, manifest, records_from_table(ds.read("sequences")), {o.object_id: o for o in objects_from_table(ds.read("objects"))}


def test_every_key_as_the_table_says(exported):
    out, manifest, rows, objects = exported
    name = "augreport"  # the recipe's name, letters and digits only
    assert manifest["light_dataset"] == name
    kept = [r for r in rows if r.quality.accepted]
    rejected = len(rows) - len(kept)
    assert manifest["rows"] == {"exported": len(kept), "skipped": {"rejected by the quality gate": rejected} if rejected else {}}
    assert {r.provenance.kind for r in kept} == {"source", "augmented"}
    for r in kept:
        d = np.load(out / name / "sequences_canonical" / r.sequence_id / "data.npz", allow_pickle=True)
        T = r.num_frames
        assert sorted(d.files) == sorted(TABLE)
        for key, (shape, kind) in TABLE.items():
            want = tuple(T if s == "T" else len(r.texts) if s == "K" else s for s in shape)
            assert d[key].shape == want and d[key].dtype.kind == kind, key
        m = d["motion"].astype(np.float64)
        np.testing.assert_allclose(m[:, :156].reshape(T, 52, 3), r.joints, atol=1e-6)
        np.testing.assert_allclose(m[:, 156:186], r.hand_rot, atol=1e-6)
        np.testing.assert_allclose(rows_to_matrix(m[:, 186:192]), r.obj_R, atol=1e-5)
        np.testing.assert_allclose(m[:, 192:195], r.obj_t, atol=1e-6)
        assert int(d["length"]) == T
        assert [t["caption"] for t in d["text"]] == list(r.texts)
        dataset, obj = str(d["seq_name"]).rsplit("_", 1)  # as LIGHT's evaluation parses it
        assert dataset.split("_")[0] == name
        mesh = (out / name / "objects" / obj / f"{obj}.obj").read_text().splitlines()
        o = objects[r.object_id]
        verts = np.array([[float(x) for x in ln.split()[1:]] for ln in mesh if ln.startswith("v ")])
        np.testing.assert_allclose(verts, o.vertices, atol=1e-5)
        pts = d["obj_points"].astype(np.float64)
        np.testing.assert_allclose(pts, o.surface_points[:340], atol=1e-7)
        local = (r.joints - r.obj_t[:, None]) @ r.obj_R  # R^T (j - t), row vectors
        for t in (0, T // 2, T - 1):
            brute = np.argmin(((local[t][:, None] - pts[None]) ** 2).sum(-1), axis=1)
            assert (d["object_cids"][t] == brute).all()
        assert (d["contact_ids"] == r.contacts).all()
        every = max(T // 8, 1)
        np.testing.assert_allclose(d["dist"][::every], signed_distance(*o.solid, local[::every]), atol=1e-5)
        np.testing.assert_array_equal(d["foot_contact"], r.foot_contacts[:, [2, 3, 0, 1]])  # joints 8, 11, 7, 10
        np.testing.assert_array_equal(np.concatenate([d["obj_bps"].ravel(), d["bps_normalize"]]), o.bps)
        beta = d["beta"]
        np.testing.assert_allclose(beta[:10], (list(r.betas[:10]) if r.betas is not None else []) +
                                   [0.0] * (10 - (0 if r.betas is None else min(len(r.betas), 10))), atol=1e-6)
        assert beta[10:].tolist() == [float(g == (r.gender or "neutral")) for g in ("male", "female", "neutral")]


def test_statistics_splits_and_object_files(exported):
    out, _, rows, objects = exported
    name = "augreport"
    kept = [r for r in rows if r.quality.accepted]
    tests = sorted(r.sequence_id for r in kept if r.split != "train")
    for f in ("test_seq.txt", "test_seq_orig.txt", "test_obj.txt", "test_obj_orig.txt"):
        assert sorted((out / "stats" / f).read_text().split()) == tests
    train = np.concatenate([np.load(out / name / "sequences_canonical" / r.sequence_id / "data.npz")["motion"]
                            for r in kept if r.split == "train"]).astype(np.float64)
    mean, std = np.load(out / "stats" / f"{name}_mean.npy"), np.load(out / "stats" / f"{name}_std.npy")
    assert mean.shape == std.shape == (195,) and mean.dtype == np.float64
    np.testing.assert_allclose(mean, train.mean(0), atol=1e-9)
    flat = train.std(0) <= 1e-8
    np.testing.assert_allclose(std[~flat], train.std(0)[~flat], rtol=1e-7)
    assert (std[flat] == 1).all() and (std > 0).all()
    # the evaluation's SDF, read as LIGHT reads it: a cube about `centroid`, side max(extents),
    # indexed [x, y, z] with corners aligned, values in half-sides
    from scipy.ndimage import map_coordinates

    for obj_dir in (out / name / "objects").iterdir():
        s = np.load(obj_dir / f"{obj_dir.name}_sdf.npz")
        assert np.allclose(np.load(obj_dir / f"{obj_dir.name}_can.npy"), np.eye(3))
        o = next(o for o in objects.values() if o.name.replace("_", "").replace("-", "") == obj_dir.name)
        side = float(s["extents"].max())
        q = np.concatenate([o.surface_points[:50], o.surface_points[:50] * 0.5 + o.surface_points[:50].mean(0) * 0.5])
        idx = ((q - s["centroid"]) * 2 / side + 1) / 2 * (s["sdf"].shape[0] - 1)
        theirs = map_coordinates(s["sdf"].astype(np.float64), idx.T, order=1, mode="nearest") * side / 2
        np.testing.assert_allclose(theirs, signed_distance(*o.solid, q), atol=0.02)  # 32^3, trilinear


class Collect:
    def __init__(self):
        self.files = {}

    def write(self, rel, data):
        self.files[rel] = data


class Tally:
    def skip(self, reason):
        raise AssertionError(reason)


def test_a_long_row_becomes_windows_of_at_most_300_frames(exported, tmp_path):
    import io
    from dataclasses import replace

    assert windows(300) == [(0, 300)] and windows(301) == [(0, 150), (150, 301)]
    assert windows(650) == [(0, 217), (217, 433), (433, 650)]
    *_, rows, objects = exported
    r = rows[0]
    k = -(-(2 * MAX_FRAMES + 50) // r.num_frames)
    long = replace(r, joints=np.concatenate([r.joints] * k)[:650], hand_rot=np.concatenate([r.hand_rot] * k)[:650],
                   obj_R=np.concatenate([r.obj_R] * k)[:650], obj_t=np.concatenate([r.obj_t] * k)[:650],
                   contacts=np.concatenate([r.contacts] * k)[:650], foot_contacts=np.concatenate([r.foot_contacts] * k)[:650])
    ds = type("D", (), {"lock": type("L", (), {"recipe_name": "aug-report"})()})()
    c = Collect()
    LightWriter(c, objects, ds).add(long, Tally())
    names = sorted(p for p in c.files if p.endswith("data.npz"))
    assert names == [f"augreport/sequences_canonical/{r.sequence_id}-w{i}/data.npz" for i in range(3)]
    motion = np.concatenate([np.load(io.BytesIO(c.files[n]), allow_pickle=True)["motion"] for n in names])
    np.testing.assert_allclose(motion[:, :156].reshape(650, 52, 3), long.joints, atol=1e-6)


def test_splits_and_statistics_of_a_build_with_test_rows(tiny_dataset, tmp_path):
    """The statistics come from the training rows only, and the split files list the others."""
    out = tmp_path / "InterAct"
    export_dataset(str(tiny_dataset), "light", out)
    rows = records_from_table(Dataset.open(str(tiny_dataset)).read("sequences"))
    tests = sorted(r.sequence_id for r in rows if r.split != "train")
    assert tests and len(tests) < len(rows)
    for f in ("test_seq.txt", "test_seq_orig.txt", "test_obj.txt", "test_obj_orig.txt"):
        assert sorted((out / "stats" / f).read_text().split()) == tests
    motion = {r.sequence_id: np.load(out / "tiny" / "sequences_canonical" / r.sequence_id / "data.npz")["motion"]
              for r in rows}
    train = np.concatenate([m for sid, m in motion.items() if sid not in tests]).astype(np.float64)
    np.testing.assert_allclose(np.load(out / "stats" / "tiny_mean.npy"), train.mean(0), atol=1e-9)


def test_names_light_would_misread(exported):
    """LIGHT's loader expands --dataset interact to its own subsets, and two objects whose names
    differ in case alone would share a folder on a case-blind disk."""
    from dataclasses import replace

    *_, rows, objects = exported
    ds = type("D", (), {"lock": type("L", (), {"recipe_name": "Inter_Act"})()})()
    a, b = list(objects.values())[:2]
    two = {a.object_id: replace(a, name="Box_1"), b.object_id: replace(b, name="box-1")}
    w = LightWriter(Collect(), two, ds)
    assert w.dataset == "interactx"
    names = {w._object(a.object_id), w._object(b.object_id)}
    assert len({n.lower() for n in names}) == 2 and "Box1" in names
