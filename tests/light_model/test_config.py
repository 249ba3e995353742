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
