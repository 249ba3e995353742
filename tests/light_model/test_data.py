"""Training windows against the rows they come from: the 195-number layout, normalisation from
stats.json, deterministic and resumable epochs, filters (split, category, kind, rejected rows),
disjoint ranks, DataLoader workers, and bad input."""

import json
import shutil

import numpy as np
import pytest
import torch

from light_model.frame import BODY, FRAME, HAND, OBJECT
from light_model.data import (Normaliser, ResumableSampler, WindowConfig, WindowDataset,
                              body_shape, frame_features)
from pipeline.records import records_from_table
from pipeline.rotation import matrix_to_rot6d
from pipeline.shards.dataset import Dataset
from schemas.errors import DatasetError


def _frames_of(rec) -> np.ndarray:
    return frame_features(rec.joints, rec.hand_rot, matrix_to_rot6d(rec.obj_R), rec.obj_t)


@pytest.fixture(scope="module")
def records(tiny_dataset):
    return {r.sequence_id: r for r in records_from_table(Dataset.open(tiny_dataset).read("sequences"))}


def test_frame_layout_is_body_hand_object():
    rng = np.random.default_rng(0)
    J, h, r6, t = rng.normal(size=(5, 52, 3)), rng.normal(size=(5, 30)), rng.normal(size=(5, 6)), rng.normal(size=(5, 3))
    x = frame_features(J, h, r6, t)
    assert x.shape == (5, FRAME) and (BODY.stop - BODY.start, HAND.stop - HAND.start, OBJECT.stop - OBJECT.start) == (66, 120, 9)
    np.testing.assert_allclose(x[:, BODY], J[:, :22].reshape(5, 66), rtol=1e-6)
    np.testing.assert_allclose(x[:, HAND], np.concatenate([J[:, 22:].reshape(5, 90), h], 1), rtol=1e-6)
    np.testing.assert_allclose(x[:, OBJECT], np.concatenate([r6, t], 1), rtol=1e-6)
    with pytest.raises(ValueError, match="hand_rot: expected 5 frames of width 30"):
        frame_features(J, h[:, :29], r6, t)


def test_normaliser_is_the_mean_and_spread_of_the_dataset_frames(tiny_dataset, records):
    norm = Normaliser.from_stats(Dataset.open(tiny_dataset).stats)
    allf = np.concatenate([_frames_of(r) for r in records.values()]).astype(np.float64)
    np.testing.assert_allclose(norm.mean, allf.mean(0), atol=1e-4)
    np.testing.assert_allclose(norm.std, np.maximum(allf.std(0), 1e-3), rtol=1e-3, atol=1e-5)
    x = allf[:7].astype(np.float32)
    np.testing.assert_allclose(norm.denormalise(norm.normalise(x)), x, atol=1e-5)
    torch.testing.assert_close(norm.normalise(torch.from_numpy(x)), torch.from_numpy(norm.normalise(x)))


def test_windows_are_the_rows_they_come_from(tiny_dataset, records):
    ds = WindowDataset(tiny_dataset, WindowConfig(length=120, split=None))
    assert len(ds) == len(records)  # one window per selected row per epoch
    seen = set()
    for i in range(len(ds)):
        item = ds[i]
        rec = records[item["sequence_id"]]
        s, n = item["start"], item["frames"]
        assert n == min(120, rec.num_frames - s) and item["mask"].sum() == n and not item["mask"][n:].any()
        assert 0 <= s <= max(rec.num_frames - 120, 0)
        want = _frames_of(rec)[s:s + n]
        np.testing.assert_allclose(ds.normaliser.denormalise(item["x"][:n].numpy()), want, atol=2e-4)
        assert not item["x"][n:].any() and not item["contacts"][n:].any()
        np.testing.assert_array_equal(item["contacts"][:n].numpy(), rec.contacts[s:s + n])
        np.testing.assert_array_equal(item["foot_contacts"][:n].numpy(), rec.foot_contacts[s:s + n])
        assert not item["foot_contacts"][n:].any()
        np.testing.assert_array_equal(item["bps"].numpy(), ds.bps[rec.object_id])
        np.testing.assert_array_equal(item["body_shape"].numpy(), body_shape(rec.betas, rec.gender))
        assert item["caption"] in rec.texts
        seen.add(rec.sequence_id)
    assert seen == set(records)


def test_short_sequences_are_padded_and_masked(tiny_dataset, records):
    longest = max(r.num_frames for r in records.values())
    ds = WindowDataset(tiny_dataset, WindowConfig(length=longest, split=None))
    frames = sorted(ds[i]["frames"] for i in range(len(ds)))
    assert frames == sorted(r.num_frames for r in records.values())  # every window starts at 0
    assert all(ds[i]["start"] == 0 for i in range(len(ds)))


def test_epochs_are_deterministic_and_resume_mid_epoch(tiny_dataset):
    cfg = WindowConfig(length=60, split=None, seed=3, shuffle_groups=1)

    def order(epoch, position=0):
        ds = WindowDataset(tiny_dataset, cfg)
        return [(ds[i]["sequence_id"], ds[i]["start"]) for i in ResumableSampler(ds, epoch, position)]

    e0, e1 = order(0), order(1)
    assert e0 == order(0) and e0 != e1 and sorted(s for s, _ in e0) == sorted(s for s, _ in e1)
    assert order(0, 5) == e0[5:]
    ds = WindowDataset(tiny_dataset, cfg)
    sampler = ResumableSampler(ds)
    sampler.advance(len(ds) - 1)
    assert sampler.state_dict() == {"epoch": 0, "position": len(ds) - 1}
    sampler.advance(1)
    assert sampler.state_dict() == {"epoch": 1, "position": 0}
    again = ResumableSampler(ds)
    again.load_state_dict({"epoch": 1, "position": 2})
    assert [(ds[i]["sequence_id"], ds[i]["start"]) for i in again] == e1[2:]


def test_ranks_read_disjoint_parts(tiny_dataset):
    parts, groups = [], []
    for rank in range(2):
        ds = WindowDataset(tiny_dataset, WindowConfig(length=60, split=None, rank=rank, world_size=2, shuffle_groups=1))
        ds.set_epoch(0)
        parts.append({r.sequence_id for r in ds._plan.rows})
        groups.append({(r.file, r.group) for r in ds._plan.rows})
        assert parts[-1]
    assert parts[0].isdisjoint(parts[1]) and groups[0].isdisjoint(groups[1])  # each rank its own row groups
    assert parts[0] | parts[1] == {r.sequence_id for r in WindowDataset(tiny_dataset, WindowConfig(length=60, split=None)).rows}


@pytest.mark.parametrize("world", [2, 3])
def test_every_rank_gets_as_many_windows_each_epoch(tiny_dataset, world):
    """Row groups of unequal sizes: each epoch every rank's plan is as long as the largest share
    (so DDP's ranks train the same number of batches), its extra windows repeat its own rows, the
    ranks' row groups stay disjoint and together hold every row once."""
    every = {r.sequence_id for r in WindowDataset(tiny_dataset, WindowConfig(length=40)).rows}
    ranks = [WindowDataset(tiny_dataset, WindowConfig(length=40, rank=k, world_size=world))
             for k in range(world)]
    sizes = {len(g) for g in _row_groups(ranks[0].rows).values()}
    assert len(sizes) > 1  # the training split's row groups are of unequal sizes: some rank is short
    padded = 0
    for epoch in range(6):
        plans = []
        for ds in ranks:
            ds.set_epoch(epoch)
            plans.append(ds._plan.rows)
        distinct = [{r.sequence_id for r in p} for p in plans]
        assert len({len(p) for p in plans}) == 1
        assert len(plans[0]) == max(len(d) for d in distinct)  # as long as the largest share, no longer
        assert set().union(*distinct) == every and sum(len(d) for d in distinct) == len(every)
        groups = [set(_row_groups(p)) for p in plans]
        assert all(groups[i].isdisjoint(groups[j]) for i in range(world) for j in range(i))
        padded += sum(len(p) - len(d) for p, d in zip(plans, distinct, strict=True))
    assert padded > 0


def _row_groups(rows) -> dict:
    out: dict = {}
    for r in rows:
        out.setdefault((r.file, r.group), []).append(r)
    return out


def test_more_processes_than_row_groups_is_an_error(tiny_dataset):
    n = len(_row_groups(WindowDataset(tiny_dataset, WindowConfig(length=40, split=None)).rows))
    ds = WindowDataset(tiny_dataset, WindowConfig(length=40, split=None, rank=0, world_size=n + 1))
    with pytest.raises(ValueError, match=rf"{n} row groups for {n + 1} processes, so rank {n} reads none"):
        ds.set_epoch(0)


def test_a_dataloader_with_workers_gives_the_same_batches(tiny_dataset):
    ds = WindowDataset(tiny_dataset, WindowConfig(length=60, split=None))

    def batches(workers):
        loader = torch.utils.data.DataLoader(ds, batch_size=4, sampler=ResumableSampler(ds), num_workers=workers)
        return [(b["sequence_id"], b["x"]) for b in loader]

    for (ida, xa), (idb, xb) in zip(batches(0), batches(2), strict=True):
        assert ida == idb
        torch.testing.assert_close(xa, xb)


def test_filters_by_split_and_category(tiny_dataset, records):
    train = WindowDataset(tiny_dataset, WindowConfig(length=60, split="train"))
    assert {r.sequence_id for r in train.rows} == {k for k, r in records.items() if r.split == "train"}
    cat = WindowDataset(tiny_dataset, WindowConfig(length=60, split=None, categories=("box",)))
    assert {r.sequence_id for r in cat.rows} == {k for k, r in records.items() if r.object_category == "box"}


def test_kinds_rejected_rows_and_the_augmented_share(augmented_dataset):
    location = augmented_dataset / "out"
    recs = records_from_table(Dataset.open(location).read("sequences"))
    kind = {r.sequence_id: (r.provenance.kind, r.quality.accepted) for r in recs}
    both = WindowDataset(location, WindowConfig(length=30, split=None))
    ids = {r.sequence_id for r in both.rows}
    assert ids == {k for k, (kd, acc) in kind.items() if acc}  # every accepted row, no rejected one
    assert {r.sequence_id for r in WindowDataset(location, WindowConfig(length=30, split=None, kinds="source")).rows} \
        == {k for k, (kd, _) in kind.items() if kd == "source"}
    shared = WindowDataset(location, WindowConfig(length=30, split=None, augmented_share=0.5))
    shared.set_epoch(0)
    n_aug = sum(r.augmented for r in shared._plan.rows)
    n_src = sum(not r.augmented for r in shared._plan.rows)
    assert n_aug == min(n_src, sum(r.augmented for r in both.rows))


def test_bad_input_is_named(tiny_dataset, tmp_path):
    with pytest.raises(ValueError, match=r"longer than every selected sequence \(the longest has (\d+); give a "
                                         r"window of at most \1 frames, e.g. --config with data: \{length: \1\}"):
        WindowDataset(tiny_dataset, WindowConfig(length=100_000, split=None))
    with pytest.raises(ValueError, match="no accepted"):
        WindowDataset(tiny_dataset, WindowConfig(length=60, categories=("sofa",)))
    with pytest.raises(ValueError, match="data.kinds"):
        WindowConfig(kinds="generated")
    with pytest.raises(ValueError, match="data.rank"):
        WindowConfig(rank=2, world_size=2)
    copy = tmp_path / "ds"
    shutil.copytree(tiny_dataset, copy)
    (copy / "stats.json").unlink()
    with pytest.raises(DatasetError, match="stats.json"):
        WindowDataset(copy, WindowConfig(length=60))
    shutil.rmtree(copy)
    shutil.copytree(tiny_dataset, copy)
    lock = json.loads((copy / "lock.json").read_text())
    lock["format_version"] += 1
    (copy / "lock.json").write_text(json.dumps(lock))
    with pytest.raises(DatasetError, match="format version"):
        WindowDataset(copy, WindowConfig(length=60))
    shutil.rmtree(copy)
    shutil.copytree(tiny_dataset, copy)
    shard = sorted((copy / "sequences").glob("*.parquet"))[0]
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0x01
    shard.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match="corrupt"):
        WindowDataset(copy, WindowConfig(length=60, split=None))
