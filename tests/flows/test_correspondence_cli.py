from conftest import write_recipe
from pipeline.correspondence import Checkpoint, cloud_of
from pipeline.correspondence.evaluate import evaluate_category, format_table
from pipeline.synthetic.library import synthetic_objects
from flows.cli import main
from pipeline.ingest import ingest
from pipeline.synthetic.shapes import CATEGORIES
from schemas.recipe import Recipe


def test_train_and_eval_commands(tmp_path, capsys):
    recipe = write_recipe(tmp_path, objects=[{"kind": "synthetic", "instances_per_category": 4, "categories": ["mug"]}],
                          sources=[{"kind": "synthetic", "num_sequences": 1, "seed": 0}])
    out = tmp_path / "ds"
    ingest(Recipe.load(recipe, CATEGORIES).with_output(out))
    ckpt = tmp_path / "mug.pt"
    assert main(["correspondence", "train", "--dataset", str(out), "--category", "mug", "--out", str(ckpt),
                 "--steps", "20", "--held-out", "1", "--threads", "1"]) == 0
    assert ckpt.is_file() and "model corr-" in capsys.readouterr().out
    assert main(["correspondence", "eval", "--dataset", str(out), "--ckpt", str(ckpt), "--pairs", "3"]) == 0
    text = capsys.readouterr().out
    assert "| mug | 3 |" in text and "network" in text and "canonical angle" in text
    # the same instances generated afresh, as the benchmark sees them, give the same table row
    fresh = [cloud_of(o.prepared) for o in synthetic_objects(4, 0, ("mug",))]
    ck = Checkpoint.load(ckpt)
    assert [c.object_id for c in fresh[:3]] == ck.object_ids
    rep = evaluate_category(ck.model, fresh[:3], fresh[3:], seed=1, max_pairs=3)
    row = format_table([rep]).splitlines()[-1]
    assert row in text.splitlines()
    # the network's own map, before the refinement: the refinement alone rescues a poor canonical
    # frame (an untrained network with it scores 0.016 here), so the bound is on the map without it
    # (0.035 for this 20-step model, 0.41 for nearest points, 0.47 for principal axes)
    assert rep.mean("network_no_refine") < 0.06 and rep.mean("network_no_refine") < 0.2 * rep.mean("nearest")
    assert rep.mean("network") <= rep.mean("network_no_refine")
    assert main(["correspondence", "train", "--dataset", str(out), "--category", "sofa", "--out",
                 str(tmp_path / "x.pt")]) == 2
    assert "sofa" in capsys.readouterr().err
    assert main(["correspondence", "train", "--dataset", str(out), "--category", "mug", "--out",
                 str(tmp_path / "x.pt"), "--threads", "0"]) == 2
    assert "--threads: must be at least 1" in capsys.readouterr().err and not (tmp_path / "x.pt").exists()


def test_eval_on_a_real_mesh_folder_reports_ground_truth_free_figures(tmp_path, capsys):
    import numpy as np
    import trimesh

    from pipeline.rotation import rotation_about_y

    lib = tmp_path / "meshes" / "crate"
    lib.mkdir(parents=True)
    for i, ext in enumerate([(0.4, 0.2, 0.3), (0.5, 0.25, 0.3), (0.35, 0.2, 0.28), (0.45, 0.3, 0.35)]):
        m = trimesh.creation.box(extents=ext)
        m.vertices[m.vertices[:, 1] > 0, 0] *= 0.8  # a tapered crate: not symmetric top to bottom
        m.export(lib / f"crate_{i}.obj")
    seqs = tmp_path / "seqs"
    seqs.mkdir()
    T = 10
    np.savez(seqs / "s.npz", joints=np.tile(np.random.default_rng(0).normal(size=(1, 52, 3)) + [0, 1, 1], (T, 1, 1)),
             obj_rot=rotation_about_y(np.zeros(T)), obj_trans=np.tile([0, 0.1, 0], (T, 1)), fps=30, up_axis="y",
             object="../meshes/crate/crate_0.obj")
    recipe = write_recipe(tmp_path, objects=[{"kind": "mesh_folder", "path": "meshes"}],
                          sources=[{"kind": "joints_npz", "path": "seqs"}])
    out = tmp_path / "ds"
    ingest(Recipe.load(recipe, CATEGORIES).with_output(out))
    ckpt = tmp_path / "crate.pt"
    assert main(["correspondence", "train", "--dataset", str(out), "--category", "crate", "--out", str(ckpt),
                 "--steps", "20", "--held-out", "1", "--threads", "1"]) == 0
    capsys.readouterr()
    assert main(["correspondence", "eval", "--dataset", str(out), "--ckpt", str(ckpt), "--pairs", "2"]) == 0
    text = capsys.readouterr().out
    assert "ground-truth-free" in text and "cycle_consistency" in text and "nan" not in text
