"""One way to take a preset with overrides: an unknown field is named in one line, with the fields
there are, wherever a preset is taken (model, guidance, evaluator, training sections)."""

import pytest

from light_model.config import with_overrides
from light_model.evaluate.evaluator import evaluator_config
from light_model.guidance import preset as guidance_preset
from light_model.model import preset as model_preset
from light_model.config import train_config


@pytest.mark.parametrize("make, where", [
    (lambda: model_preset("tiny", widht=32), "model"),
    (lambda: guidance_preset("paper", omega=2.0), "guidance"),
    (lambda: evaluator_config("tiny", {"stepz": 3}), "evaluator config"),
    (lambda: train_config("tiny", {"optim": {"lr_": 1.0}}), "config.optim"),
    (lambda: train_config("tiny", {"data": {"rank": 1}}), "config.data"),  # set by the code, not the user
])
def test_an_unknown_field_is_named(make, where):
    with pytest.raises(ValueError, match=rf"^{where}: unknown field\(s\) \[.+\] \(fields: \["):
        make()


def test_overrides_replace_and_checks_still_run():
    m = model_preset("tiny", width=32, heads=2)
    assert (m.width, m.heads, m.layers) == (32, 2, model_preset("tiny").layers)
    assert guidance_preset("paper", delta=100).delta == 100
    with pytest.raises(ValueError):  # the dataclass's own check (width not divisible by heads)
        model_preset("tiny", width=33, heads=2)
    from light_model.guidance import GuidanceConfig

    base = GuidanceConfig()
    assert with_overrides(base, None, "x") == base


def test_the_cpu_preset_is_the_tiny_model_with_its_recipe_and_round_trips():
    from light_model.config import config_from_dict

    cpu, tiny = train_config("cpu"), train_config("tiny")
    assert cpu.model == tiny.model and cpu.data.frame == "canonical" and tiny.data.frame == "world"
    assert (cpu.loss.bone, cpu.loss.v, cpu.loss.fs, cpu.optim.steps, cpu.optim.decay_steps) == (30.0, 1.0, 20.0, 3000, 3000)
    assert config_from_dict(cpu.to_dict()) == cpu
    assert train_config("cpu", {"optim": {"steps": 10}}).optim.steps == 10


def test_a_preset_that_does_not_exist_is_one_line(capsys, tmp_path):
    from flows.cli import main

    assert main(["train", "--dataset", str(tmp_path), "--preset", "huge", "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "preset: must be one of ['cpu', 'paper', 'tiny'], got 'huge'" in err
    assert not (tmp_path / "run").exists()
