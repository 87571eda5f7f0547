"""The trainer's DDP path: ``torchrun --nproc_per_node 2`` (gloo, CPU) on a tiny rendered split, the
ranks' weights compared after the run, and the checkpoint resumed in a single process.

Each rank writes its final weights (``dclpose.model.train.RANK_STATE_ENV``, set by this test only).
The check is not a tautology: both ranks start from the same --init weights, but they train on
different samples (DistributedSampler; shown by their BatchNorm running statistics, which DDP does
not average), so their parameters agree only if the gradients are really averaged and every rank
steps with the same learning rate. The run is cut by a time budget (--max-minutes) with rank 0
validating every few steps: the learning rate then follows each rank's clock (the larger of the step
and time fractions once --warmup-steps are done) and each rank would stop at its own step, so the
ranks must agree on both (without that agreement rank 1 trained on alone and crashed in gloo).
"""

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from test_training_pipeline import data  # noqa: F401  (the tiny rendered train / val splits)

from dclpose.model.checkpoint import load_checkpoint, save_checkpoint
from dclpose.model.config import DCLConfig
from dclpose.model.network import DCLNet
from dclpose.model.train import RANK_STATE_ENV
from dclpose.model.train import main as train_main

ROOT = Path(__file__).resolve().parents[1]
COMMON = ["--threads", "1", "--log-every", "2"]
BUDGET_MIN = 0.1  # the DDP run trains for 6 s (the step count it reaches depends on the machine)


def train_steps(run: Path) -> list[int]:
    with open(run / "log.csv") as f:
        return [int(r["step"]) for r in csv.DictReader(f) if r["kind"] == "train"]


@pytest.mark.slow
def test_ddp_ranks_hold_identical_weights_and_the_checkpoint_resumes(data, tmp_path, monkeypatch):  # noqa: F811
    torch.manual_seed(0)
    cfg = DCLConfig.tiny()
    init = save_checkpoint(tmp_path / "init.pt", DCLNet(cfg), cfg)
    run, dump = tmp_path / "run", tmp_path / "ranks"
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")
    }
    env.update(OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1", **{RANK_STATE_ENV: str(dump)})
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node",
        "2",
        "-m",
        "dclpose.model.train",
        "--data",
        str(data),
        "--preset",
        "tiny",
        "--out",
        str(run),
        "--init",
        str(init),
        "--max-steps",
        "1000",
        "--max-minutes",
        str(BUDGET_MIN),
        "--batch-size",
        "2",
        "--warmup-steps",
        "2",
        "--val-every",
        "5",
        "--val-samples",
        "2",
        *COMMON,
    ]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-6000:]

    ranks = [load_checkpoint(dump / f"rank{r}.pt") for r in (0, 1)]
    n = ranks[0]["schedule"]["step"]
    assert 1 <= n < 1000, "the time budget did not end the run"
    assert [(c["schedule"]["rank"], c["schedule"]["world_size"], c["schedule"]["step"]) for c in ranks] == [
        (0, 2, n),
        (1, 2, n),
    ]
    net = DCLNet(cfg)
    params = [name for name, _ in net.named_parameters()]
    start = load_checkpoint(init)["model"]
    w0, w1 = ranks[0]["model"], ranks[1]["model"]
    different = [k for k in params if not torch.equal(w0[k], w1[k])]
    assert not different, f"the ranks' parameters differ after the run: {different[:5]}"
    moved = [k for k in params if not torch.equal(w0[k], start[k])]
    assert len(moved) > 0.8 * len(params), "training barely changed the weights"
    stats = [k for k in w0 if k.endswith("running_mean")]
    assert stats and any(not torch.equal(w0[k], w1[k]) for k in stats), "the ranks saw the same samples"

    # rank 0 wrote the checkpoint: its weights, the whole run's schedule and TrainConfig
    last = load_checkpoint(run / "last.pt")
    assert last.keys() >= {"format", "config", "model", "train", "schedule", "optimizer"}
    assert all(torch.equal(last["model"][k], w0[k]) for k in w0)
    assert last["schedule"]["step"] == n and last["schedule"]["samples"] == n * 2 * 2
    assert last["schedule"]["world_size"] == 2
    assert last["train"]["batch_size"] == 2 and last["train"]["warmup_steps"] == 2
    assert last["train"]["init"] == str(init) and last["train"]["val_every"] == 5
    assert train_steps(run) == list(range(2, n + 1, 2))
    assert (run / "best.pt").is_file() and (run / "config.json").is_file()

    # ... and resumes in one process: the step counter and the samples go on, the TrainConfig is kept
    for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        monkeypatch.delenv(k, raising=False)
    m = n + 3
    train_main(["--out", str(run), "--resume", "--max-steps", str(m), *COMMON])
    resumed = load_checkpoint(run / "last.pt")
    assert resumed["schedule"]["step"] == m and resumed["schedule"]["samples"] == n * 2 * 2 + 3 * 2
    assert resumed["schedule"]["world_size"] == 1
    assert resumed["train"] == {**last["train"], "max_steps": m}
    assert train_steps(run) == list(range(2, m + 1, 2))
    assert any(not torch.equal(resumed["model"][k], w0[k]) for k in params)
