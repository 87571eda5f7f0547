"""The checkpoint format (dclpose.model.checkpoint) and the training config (TrainConfig): round trips,
checkpoints written before the format had a version (the committed demo model among them), resume rules."""

from pathlib import Path

import pytest
import torch

from dclpose.model.checkpoint import (
    FORMAT_VERSION,
    load_checkpoint,
    load_model_checkpoint,
    model_from_checkpoint,
    save_checkpoint,
    train_config,
)
from dclpose.model.config import DCLConfig, TrainConfig
from dclpose.model.network import DCLNet

ROOT = Path(__file__).resolve().parents[1]

# the argparse namespace a format-1 checkpoint kept as "args" (before --augment / --val-masks existed)
OLD_ARGS = {
    "data": "data/demo",
    "train_split": "train",
    "val_split": "val",
    "val_samples": 400,
    "preset": "tiny",
    "set": ["grid=8"],
    "out": "runs/old",
    "resume": False,
    "batch_size": 8,
    "lr": 0.0005,
    "epochs": 50.0,
    "max_minutes": 95.0,
    "max_steps": 9000,
    "bf16": True,
    "threads": None,
    "log_every": 20,
    "val_every": 1000,
    "seed": 0,
    "no_augment": False,
    "init": None,
}


def inputs(n=64, seed=1):
    g = torch.Generator().manual_seed(seed)
    return [torch.rand(2, n, 3, generator=g) - 0.5, torch.rand(2, n, 3, generator=g)] * 2


def test_round_trip_keeps_weights_configs_schedule_and_optimizer(tmp_path):
    torch.manual_seed(0)
    cfg = DCLConfig.tiny(refine_iters=1)
    net = DCLNet(cfg)
    opt = torch.optim.Adam(net.parameters())
    net(*inputs())["R"].sum().backward()
    opt.step()
    train = TrainConfig(data="data/x", preset="tiny", overrides=("refine_iters=1",), batch_size=4, bf16=True)

    class Wrapped(torch.nn.Module):  # what DistributedDataParallel looks like: the network as .module
        def __init__(self, module):
            super().__init__()
            self.module = module

    path = save_checkpoint(
        tmp_path / "a.pt",
        Wrapped(net),
        cfg,
        train=train,
        optimizer=opt,
        schedule={"step": 3, "samples": 12, "best": -1.0, "elapsed_s": 1.5, "world_size": 1},
    )
    assert path == tmp_path / "a.pt" and sorted(p.name for p in tmp_path.iterdir()) == ["a.pt"]  # no temp file left
    ckpt = load_checkpoint(path)
    assert ckpt["format"] == FORMAT_VERSION == 2
    assert ckpt["config"] == cfg.to_dict() and train_config(ckpt) == train
    assert ckpt["schedule"]["step"] == 3 and set(ckpt["optimizer"]) == {"state", "param_groups"}
    assert set(ckpt["model"]) == set(net.state_dict())
    back, cfg_back = model_from_checkpoint(ckpt)
    assert cfg_back == cfg and not back.training
    net.eval()
    with torch.no_grad():
        torch.testing.assert_close(back(*inputs())["R"], net(*inputs())["R"], rtol=0, atol=0)
    # a state_dict saves the same; with half=True in fp16 (a release), loaded back in fp32
    release = load_checkpoint(save_checkpoint(tmp_path / "r.pt", net.state_dict(), cfg, half=True))
    assert release["train"] is None and release["schedule"] == {} and "optimizer" not in release
    assert {v.dtype for v in release["model"].values() if v.is_floating_point()} == {torch.float16}
    half, _, _ = load_model_checkpoint(tmp_path / "r.pt")
    assert {p.dtype for p in half.parameters()} == {torch.float32}


def test_format_1_checkpoints_still_load(tmp_path):
    torch.manual_seed(0)
    cfg = DCLConfig.tiny()
    net = DCLNet(cfg)
    old = {
        "config": cfg.to_dict(),
        "model": net.state_dict(),
        "optimizer": torch.optim.Adam(net.parameters()).state_dict(),
        "schedule": {"step": 7, "samples": 56, "best": 12.5, "elapsed_s": 60.0},
        "args": OLD_ARGS,
    }
    torch.save(old, tmp_path / "old.pt")
    back, cfg_back, ckpt = load_model_checkpoint(tmp_path / "old.pt")
    assert ckpt["format"] == 1 and cfg_back == cfg and ckpt["args"] == OLD_ARGS
    assert all(torch.equal(v, net.state_dict()[k]) for k, v in back.state_dict().items())
    train = train_config(ckpt)
    assert (train.data, train.preset, train.overrides, train.batch_size, train.lr, train.max_steps, train.bf16) == (
        "data/demo",
        "tiny",
        ("grid=8",),
        8,
        0.0005,
        9000,
        True,
    )
    # options those runs did not have take the values they trained with
    assert train.augment == "classic" and train.val_masks == "exact" and train.warmup_steps == 200
    assert TrainConfig.from_legacy_args({**OLD_ARGS, "no_augment": True}).augment == "none"
    # the run folder's config.json of those runs held every option as a string
    as_strings = {k: str(v) for k, v in OLD_ARGS.items() if k != "set"}
    assert TrainConfig.from_legacy_args(as_strings) == TrainConfig.from_legacy_args({**OLD_ARGS, "set": []})
    # an args dict that does not convert leaves the weights loadable
    torch.save({**old, "args": {"preset": "huge"}}, tmp_path / "odd.pt")
    assert load_checkpoint(tmp_path / "odd.pt")["train"] is None
    # the oldest test checkpoints: config and weights only
    torch.save({"config": cfg.to_dict(), "model": net.state_dict()}, tmp_path / "bare.pt")
    bare = load_checkpoint(tmp_path / "bare.pt")
    assert bare["train"] is None and bare["schedule"] == {} and bare["format"] == 1


def test_the_committed_demo_model_loads():
    path = ROOT / "checkpoints" / "demo" / "model.pt"  # the fp16 release of demo model v3 (read only)
    net, cfg, ckpt = load_model_checkpoint(path)
    assert ckpt["format"] == 2 and cfg == DCLConfig.demo() and "optimizer" not in ckpt
    assert {p.dtype for p in net.parameters()} == {torch.float32}
    assert ckpt["schedule"]["step"] == 8000  # the end of its schedule (docs/RESULTS.md)
    train = train_config(ckpt)
    assert (train.preset, train.lr, train.bf16, train.augment, train.val_masks, train.train_split) == (
        "demo",
        0.0005,
        True,
        "realistic",
        "segmenter",
        "train,train_cam",
    )


def test_not_a_checkpoint_and_newer_formats_are_refused(tmp_path):
    torch.save({"weights": torch.zeros(1)}, tmp_path / "x.pt")
    with pytest.raises(ValueError, match="not a dclpose checkpoint"):
        load_checkpoint(tmp_path / "x.pt")
    cfg = DCLConfig.tiny()
    torch.save({"format": FORMAT_VERSION + 1, "config": cfg.to_dict(), "model": {}}, tmp_path / "new.pt")
    with pytest.raises(ValueError, match="format 3"):
        load_checkpoint(tmp_path / "new.pt")


def test_train_config_round_trip_and_checks():
    t = TrainConfig(data="d", overrides=("grid=8", "fda=p2p"), max_steps=10, init="w.pt")
    assert TrainConfig.from_dict(t.to_dict()) == t and t.to_dict()["overrides"] == ["grid=8", "fda=p2p"]
    with pytest.raises(ValueError, match="unknown TrainConfig keys"):
        TrainConfig.from_dict({"lr": 0.1, "momentum": 0.9})
    for bad in ({"augment": "heavy"}, {"val_masks": "blurry"}, {"batch_size": 0}, {"lr": 0.0}, {"preset": "x"}):
        with pytest.raises(ValueError):
            TrainConfig(**bad)


def test_resume_keeps_the_run_and_changes_only_what_may_change(tmp_path):
    run = TrainConfig(data=str(tmp_path / "data"), preset="tiny", batch_size=4, lr=5e-4, max_steps=100, val_every=50)
    assert run.resume_with({}) == run
    # the same options again (scripts pass their whole command line) are fine, paths compared resolved
    same = {"data": str(tmp_path / "x" / ".." / "data"), "preset": "tiny", "batch_size": 4, "lr": 5e-4}
    assert run.resume_with(same) == run
    # the schedule, the training splits and the validation cadence may change
    more = run.resume_with({"max_steps": 300, "train_split": "train,train_cam", "val_every": 20, "val_samples": 9})
    assert (more.max_steps, more.train_split, more.val_every, more.val_samples, more.lr) == (
        300,
        "train,train_cam",
        20,
        9,
        5e-4,
    )
    # a schedule given in epochs alone replaces the run's step count
    by_epochs = run.resume_with({"epochs": 80})
    assert by_epochs.epochs == 80.0 and by_epochs.max_steps is None
    with pytest.raises(ValueError, match=r"lr=0\.1 .*batch_size=8"):
        run.resume_with({"lr": 0.1, "batch_size": 8, "max_steps": 200})
