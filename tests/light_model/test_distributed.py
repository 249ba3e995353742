"""Training in two processes, as torchrun launches it (gloo on the CPU): row groups of unequal
sizes (some epochs give one rank fewer windows than a batch), several epochs, a SIGTERM that reaches
one rank only, and the resumed run."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from light_model.checkpoint import CHECKPOINT, load_checkpoint

SCRIPT = """
import json, os, signal, sys
import torch
from light_model.config import train_config
from light_model.train import train
dataset, out, steps, resume, over, term_at, ends = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4] == "resume", sys.argv[5], int(sys.argv[6]), sys.argv[7]

def on_batch(step, batch):  # rank 1 alone is told to stop, twice (as torchrun passes its own on), while step term_at trains
    if step == term_at and os.environ["RANK"] == "1":
        os.kill(os.getpid(), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGTERM)

real, sent = torch.distributed.all_reduce, []

def recording(t, *args, **kw):  # what this rank gives the step's all-reduce of its numbers
    sent.append(t.tolist())
    return real(t, *args, **kw)

torch.distributed.all_reduce = recording
r = train(dataset, out, None if resume else train_config("tiny", json.loads(over)), resume=resume, steps=steps,
          on_batch=on_batch)
with open(f"{ends}-{os.environ['RANK']}.json", "w") as f:
    json.dump({"rank": int(os.environ["RANK"]), "step": r.step, "signal": r.signal, "sent": sent[-1]}, f)
"""

# the training split's row groups hold 4, 4 and 3 rows: the ranks' shares are 7 and 4 windows, so at
# batch 3 one rank would train 2 batches an epoch and the other 1 (their epochs apart) without padding
CONFIG = {"model": {"width": 32, "ff": 64}, "data": {"length": 40, "shuffle_groups": 1},
          "optim": {"batch_size": 3, "warmup_steps": 2, "decay_steps": 20},
          "run": {"log_every": 1, "val_split": "none", "ckpt_every": 1000}}


def _torchrun(tmp_path, dataset, out, steps: int, resume: bool = False, term_at: int = -1) -> list[dict]:
    """What each rank's train() returned (step, signal), by rank."""
    script, ends = tmp_path / "ddp_train.py", tmp_path / f"ends-{out.name}-{steps}"
    script.write_text(SCRIPT)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    p = subprocess.Popen([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                          str(script), str(dataset), str(out), str(steps), "resume" if resume else "new",
                          json.dumps(CONFIG), str(term_at), str(ends)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, env=env, start_new_session=True)
    try:
        stdout, stderr = p.communicate(timeout=300)  # a rank left waiting for the other would hang here
    finally:
        if p.poll() is None:  # torchrun and its workers (their own process group)
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    assert p.returncode == 0, stderr[-3000:]
    return [json.loads(Path(f"{ends}-{rank}.json").read_text()) for rank in range(2)]


def _without_sent(ends: list[dict]) -> list[dict]:
    return [{k: v for k, v in e.items() if k != "sent"} for e in ends]


def test_two_processes_train_in_step_over_uneven_epochs_stop_together_and_resume_exactly(tiny_dataset, tmp_path):
    ends = _torchrun(tmp_path, tiny_dataset, tmp_path / "whole", 10)
    assert _without_sent(ends) == [{"rank": 0, "step": 10, "signal": None}, {"rank": 1, "step": 10, "signal": None}]
    whole = load_checkpoint(tmp_path / "whole" / CHECKPOINT)
    assert whole["step"] == 10
    samplers = whole["samplers"]
    assert len(samplers) == 2 and samplers[0] == samplers[1]  # the ranks' epochs in step
    assert samplers[0]["epoch"] >= 3
    train_lines = [r for r in map(json.loads, (tmp_path / "whole" / "metrics.jsonl").read_text().splitlines())
                   if r["kind"] == "train"]
    assert [r["step"] for r in train_lines] == list(range(1, 11))  # rank 0 alone writes the log
    # the logged figures of the last step: the means of what the ranks had (their losses differ),
    # in the order they were reduced; the two stop flags after them were 0
    a, b = ends[0]["sent"], ends[1]["sent"]
    logged = [v for k, v in train_lines[-1].items() if k not in ("step", "kind")][: len(a) - 2]
    assert a[0] != b[0] and a[-2:] == b[-2:] == [0.0, 0.0]
    assert logged == pytest.approx([(x + y) / 2 for x, y in zip(a[:-2], b[:-2], strict=True)], rel=1e-6)

    # SIGTERM to rank 1 while it trains step 4 (index 3), and a copy: both ranks finish that step, stop there
    ends = _torchrun(tmp_path, tiny_dataset, tmp_path / "half", 10, term_at=3)
    assert _without_sent(ends) == [{"rank": 0, "step": 4, "signal": 15}, {"rank": 1, "step": 4, "signal": 15}]
    assert load_checkpoint(tmp_path / "half" / CHECKPOINT)["step"] == 4
    _torchrun(tmp_path, tiny_dataset, tmp_path / "half", 10, resume=True)
    half = load_checkpoint(tmp_path / "half" / CHECKPOINT)
    assert half["samplers"] == samplers
    for part in ("model", "ema"):
        for k in whole[part]:
            assert torch.equal(whole[part][k], half[part][k]), (part, k)
