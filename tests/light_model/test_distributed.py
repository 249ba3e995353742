"""Training in two processes, as torchrun launches it (gloo on the CPU): row groups of unequal
sizes (some epochs give one rank fewer windows than a batch), several epochs, a resumed run."""

import json
import os
import subprocess
import sys

import torch

from light_model.checkpoint import CHECKPOINT, load_checkpoint

SCRIPT = """
import json, sys
from light_model.config import train_config
from light_model.train import train
dataset, out, steps, resume, over = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4] == "resume", sys.argv[5]
train(dataset, out, None if resume else train_config("tiny", json.loads(over)), resume=resume, steps=steps)
"""

# the training split's row groups hold 4, 4 and 3 rows: a rank's share is 3 to 8 windows an epoch,
# so with batch 4 one rank would have no full batch in some epochs, the other one or two
CONFIG = {"model": {"width": 32, "ff": 64}, "data": {"length": 40, "shuffle_groups": 1},
          "optim": {"batch_size": 4, "warmup_steps": 2, "decay_steps": 20},
          "run": {"log_every": 1, "val_split": "none", "ckpt_every": 1000}}


def _torchrun(tmp_path, dataset, out, steps: int, resume: bool = False) -> None:
    script = tmp_path / "ddp_train.py"
    script.write_text(SCRIPT)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    p = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                        str(script), str(dataset), str(out), str(steps), "resume" if resume else "new",
                        json.dumps(CONFIG)], capture_output=True, text=True, timeout=300, env=env)
    assert p.returncode == 0, p.stderr[-3000:]


def test_two_processes_train_in_step_over_uneven_epochs_and_resume_exactly(tiny_dataset, tmp_path):
    _torchrun(tmp_path, tiny_dataset, tmp_path / "whole", 10)
    whole = load_checkpoint(tmp_path / "whole" / CHECKPOINT)
    assert whole["step"] == 10
    samplers = whole["samplers"]
    assert len(samplers) == 2 and samplers[0] == samplers[1]  # the ranks' epochs in step
    assert samplers[0]["epoch"] >= 3
    train_lines = [r for r in map(json.loads, (tmp_path / "whole" / "metrics.jsonl").read_text().splitlines())
                   if r["kind"] == "train"]
    assert [r["step"] for r in train_lines] == list(range(1, 11))  # rank 0 alone writes the log

    _torchrun(tmp_path, tiny_dataset, tmp_path / "half", 5)
    _torchrun(tmp_path, tiny_dataset, tmp_path / "half", 10, resume=True)
    half = load_checkpoint(tmp_path / "half" / CHECKPOINT)
    assert half["samplers"] == samplers
    for part in ("model", "ema"):
        for k in whole[part]:
            assert torch.equal(whole[part][k], half[part][k]), (part, k)
