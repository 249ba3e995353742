"""The ablation's verdict rule: a difference decides when it is larger than two pooled seed
standard deviations, in the paper's direction (confirmed) or against it (contradicted); whether
a model reached its plateau; which models a recipe's comparisons need."""

import json
from pathlib import Path

import numpy as np
import pytest

from light_model.evaluate.ablate import (COLUMNS, COMPARISONS, CONFIGS, SAMPLE_SETS, claim_verdicts, comparison_markdown,
                                        needed, plateau, pooled, unseen_subsets, validation_every, verdict)


def test_the_rule_on_known_answers():
    assert verdict((0.50, 0.02, 3), (0.60, 0.02, 3), +1) == ("confirmed", pytest.approx(5.0))
    assert verdict((0.60, 0.02, 3), (0.50, 0.02, 3), +1) == ("contradicted", pytest.approx(-5.0))
    assert verdict((10.0, 1.0, 3), (7.0, 1.0, 3), -1) == ("confirmed", pytest.approx(3.0))  # FID: lower is better
    # pooled sd sqrt((0.03^2 + 0.04^2) / 2) = 0.0354: a difference of 0.07 is 1.98 sd, undecided
    v, z = verdict((0.50, 0.03, 3), (0.57, 0.04, 3), +1)
    assert v == "undecided" and z == pytest.approx(0.07 / np.sqrt((0.03**2 + 0.04**2) / 2))
    assert verdict((0.50, None, 1), (0.90, 0.01, 3), +1) == ("undecided", None)  # one seed: no spread
    assert verdict((None, None, 0), (0.90, 0.01, 3), +1) == ("undecided", None)


def _tables(values: dict[str, list[float]]) -> list[dict]:
    """One evaluation table per seed whose sample row holds ``values[metric][seed]``."""
    seeds = len(next(iter(values.values())))
    return [{"rows": [{"metrics": {}}, {"metrics": {k: {"values": [values.get(k, [1.0] * seeds)[s]]} for k in COLUMNS}}]}
            for s in range(seeds)]


def test_claims_from_per_seed_tables():
    base = {"top3": [0.30, 0.32, 0.31], "fid": [5.0, 5.2, 4.8], "c_f1": [0.5, 0.5, 0.5], "penetration": [0.01, 0.01, 0.01]}
    better = {"top3": [0.60, 0.62, 0.61], "fid": [5.1, 4.9, 5.0], "c_f1": [0.5, 0.5, 0.5], "penetration": [0.01, 0.01, 0.01]}
    worse = {**better, "top3": [0.10, 0.11, 0.12]}
    mixed = {**better, "fid": [9.0, 9.1, 9.2]}
    for new, want in ((better, "confirmed"), (worse, "contradicted"), (mixed, "undecided")):
        results = {("separate+aug", "cfg", "all"): _tables(base), ("separate+aug", "light", "all"): _tables(new)}
        v = claim_verdicts("guidance", results)["all"]
        assert v["verdict"] == want, v
        assert set(v["metrics"]) == set(COMPARISONS["guidance"]["claim"])
        assert v["metrics"]["fid"]["verdict"] == ("contradicted" if new is mixed else "undecided")
        assert pooled(results[("separate+aug", "light", "all")], 1)["top3"][2] == 3
        gt = {"all": {"rows": [{"motions": 9, "metrics": {k: {"mean": 1.0} for k in COLUMNS}}]}}
        md = comparison_markdown("guidance", results, gt, "light-hoi ablate x.yaml", 32)
        assert f"**Claim (all): {want}**" in md and "R@3 " in md


def test_unseen_subsets_on_hand_made_rows():
    rows = [("a", "train", "box"), ("b", "test", "box"), ("c", "test", "mug"), ("d", "train", "chair"),
            ("e", "test", "chair"), ("f", "val", "mug")]  # no mug trains: its test row is cross-category
    assert unseen_subsets(rows) == {"all": {"b", "c", "e"}, "in-category": {"b", "e"}, "cross-category": {"c"}}
    assert unseen_subsets([("a", "train", "box")]) == {"all": set(), "in-category": set(), "cross-category": set()}


def test_pooled_is_the_mean_of_per_seed_means_and_their_spread():
    # three seeds, each with its repeats: per-seed means 0.2, 0.4, 0.9
    per_seed = [[0.1, 0.3], [0.4, 0.4, 0.4], [0.9]]
    tables = [{"rows": [{"metrics": {}}, {"metrics": {k: {"values": v if k == "top3" else []} for k in COLUMNS}}]}
              for v in per_seed]
    mean, sd, n = pooled(tables, 1)["top3"]
    assert n == 3 and mean == pytest.approx(0.5)
    assert sd == pytest.approx(np.sqrt(((0.2 - 0.5) ** 2 + (0.4 - 0.5) ** 2 + (0.9 - 0.5) ** 2) / 2))
    assert pooled(tables, 1)["fid"] == (None, None, 0)  # no values in any seed
    # one Markdown cell: the w/ guidance row's R@3 holds that mean and spread
    results = {("separate+aug", "cfg", "all"): tables, ("separate+aug", "light", "all"): tables}
    gt = {"all": {"rows": [{"motions": 9, "metrics": {k: {"mean": 1.0} for k in COLUMNS}}]}}
    md = comparison_markdown("guidance", results, gt, "light-hoi ablate x.yaml", 32)
    head = next(ln for ln in md.splitlines() if ln.startswith("| Subset"))
    col = [c.strip() for c in head.strip("|").split("|")].index("R@3 (b=32)")
    line = next(ln for ln in md.splitlines() if "w/ guidance" in ln)
    assert [c.strip() for c in line.strip("|").split("|")][col] == f"{0.5:.3f} ± {sd:.3f}"


def test_plateau_on_known_records():
    # x0 at three quarters of 400 steps (step 300) 0.104, the best 0.100: within 5% -> at its plateau
    flat = [(0, 1.0), (100, 0.3), (200, 0.15), (300, 0.104), (400, 0.100)]
    assert plateau(flat) == {"steps": 400, "best": 0.100, "three_quarters": 0.104, "final": 0.100, "reached": True}
    still = [(0, 1.0), (100, 0.3), (200, 0.15), (300, 0.12), (400, 0.100)]  # the last quarter gained 20%
    assert plateau(still)["reached"] is False
    # the last validation at or before 3/4 of the steps: 300 steps validated every 100 -> step 200,
    # not the last one (which would always be within 5% of the best of an improving run)
    short = plateau([(0, 1.0), (100, 0.5), (200, 0.3), (300, 0.2)])
    assert short["three_quarters"] == 0.3 and short["reached"] is False
    assert plateau([(0, 1.0), (250, 0.2), (350, 0.104), (400, 0.1)])["three_quarters"] == 0.2
    # a run that got worse at the end is judged against its best, not its last
    worse = plateau([(0, 1.0), (100, 0.1), (200, 0.2)])
    assert worse["reached"] is False and worse["best"] == 0.1 and worse["final"] == 0.2
    # a run that diverged is not at its plateau, however good it was before
    diverged = plateau([(0, 1.0), (100, 0.5), (200, float("nan")), (300, float("nan"))])
    assert diverged["reached"] is False and diverged["steps"] == 300
    assert plateau([])["reached"] is None and plateau([(10, 0.5)])["reached"] is None


def test_the_cadence_validates_at_three_quarters():
    """validation_every against the obviously correct search: the largest interval of at most
    ``most`` that hits both the last step and three quarters of it (or only the last step)."""
    def slow(steps, most):
        marks = [steps, 3 * steps // 4] if steps % 4 == 0 else [steps]
        return next(k for k in range(most, 0, -1) if all(m % k == 0 for m in marks))

    assert validation_every(600) == 75 and validation_every(400) == 100 and validation_every(1500) == 75
    assert validation_every(1000, 100) == 50 and validation_every(7) == 7 and validation_every(4) == 1
    for steps in range(1, 700, 7):
        for most in (1, 10, 100, 250):
            k = validation_every(steps, most)
            assert k == slow(steps, most), (steps, most)
            if steps % 4 == 0:
                assert (3 * steps // 4) % k == 0 and plateau([(s, 1.0) for s in range(0, steps + 1, k)])[
                    "three_quarters"] is not None
    with pytest.raises(ValueError, match="steps and most"):
        validation_every(0)


def test_an_ablation_model_validates_at_three_quarters_unless_the_recipe_says(tmp_path):
    from dataclasses import replace

    from light_model.config import train_config
    from light_model.evaluate.ablate import AblationSpec

    recipe = (Path(__file__).parents[2] / "data_manifests" / "ablate-cpu-tokens.yaml").read_text()
    (tmp_path / "r.yaml").write_text(recipe)
    spec = replace(AblationSpec.load(tmp_path / "r.yaml"), train_steps=600)  # the preset's 100 would miss 450
    config = train_config(spec.train_preset, spec.train_overrides_for("separate+aug", 1))
    assert (config.optim.steps, config.run.val_every) == (600, 75)
    own = recipe.replace("  seeds: [0, 1, 2]", "  seeds: [0, 1, 2]\n  overrides: {run: {val_every: 40}}")
    (tmp_path / "r.yaml").write_text(own)
    spec = replace(AblationSpec.load(tmp_path / "r.yaml"), train_steps=600)
    assert train_config(spec.train_preset, spec.train_overrides_for("separate+aug", 1)).run.val_every == 40


def test_a_run_reads_back_its_validations(tmp_path):
    from light_model.train import validations

    lines = [{"step": 0, "kind": "validation", "x0": 1.0, "ema_x0": 1.0}, {"step": 10, "kind": "train", "loss": 0.5},
             {"step": 100, "kind": "validation", "x0": 0.3, "ema_x0": 0.35},
             {"step": 100, "kind": "validation", "x0": 0.3, "ema_x0": 0.33}]  # a resumed run logged 100 again
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines) + '{"step": 200, "ki')
    assert validations(tmp_path) == [(0, 1.0), (100, 0.33)]
    assert validations(tmp_path, "x0") == [(0, 1.0), (100, 0.3)]
    assert validations(tmp_path / "nothing") == []


def test_the_comparisons_named_need_only_their_models():
    assert needed(("guidance",)) == (["separate+aug"], [("separate+aug", "light"), ("separate+aug", "cfg")])
    assert needed(("augmentation",)) == (["separate+aug", "separate+source"],
                                         [("separate+aug", "light"), ("separate+source", "light")])
    assert needed(tuple(COMPARISONS)) == (list(CONFIGS), list(SAMPLE_SETS))


def test_the_shipped_ablation_recipes_load():
    """Every ablation recipe in data_manifests/ reads and checks (a broken one fails here, not an
    hour into a run); those past the quick look (ablate-cpu) name fewer comparisons and three seeds."""
    from light_model.evaluate.ablate import AblationSpec

    recipes = sorted((Path(__file__).parents[2] / "data_manifests").glob("ablate-*.yaml"))
    specs = {p.stem: AblationSpec.load(p) for p in recipes}
    assert {"ablate-cpu", "ablate-cpu-guidance", "ablate-cpu-claims"} <= set(specs)
    for name, spec in specs.items():
        assert spec.name == name
        if name != "ablate-cpu":
            assert len(spec.comparisons) < len(COMPARISONS) and len(spec.seeds) >= 3, name


def test_the_shipped_training_configs_load():
    """Every training config in data_manifests/ (train-*.yaml, for `train --preset cpu --config`)
    reads into a configuration of the `cpu` preset."""
    import yaml

    from light_model.config import train_config

    configs = sorted((Path(__file__).parents[2] / "data_manifests").glob("train-*.yaml"))
    assert configs
    for path in configs:
        config = train_config("cpu", yaml.safe_load(path.read_text()))
        assert config.preset == "cpu", path
    assert train_config("cpu", yaml.safe_load(configs[0].read_text())).loss.fs == 50.0
