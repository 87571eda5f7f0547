"""Crops -> dataset -> train CLI -> evaluate CLI on a tiny rendered split (tiny config, seconds)."""

import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from dclpose.core.bop.results import HEADER, read_results_csv
from dclpose.core.objects import load_object_models
from dclpose.model.checkpoint import load_model_checkpoint
from dclpose.model.crops import load_or_build_crops
from dclpose.model.dataset import Augment, PoseDataset
from dclpose.model.evaluate import main as evaluate_main
from dclpose.model.train import main as train_main
from dclpose.synth.cli import generate
from dclpose.synth.scenes import SceneConfig

torch.set_num_threads(1)
CFG = replace(
    SceneConfig(),
    width=160,
    height=120,
    frames_per_scene=3,
    objects_per_scene=(3, 4),
    distractors_per_scene=(0, 1),
    distance_m=(0.35, 0.5),
)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("pipeline")
    generate(root, "train", 2, CFG, seed=3, workers=1, progress=False, obj_ids=[1, 5, 7, 8])
    generate(root, "val", 1, CFG, seed=3, workers=1, progress=False, obj_ids=[1, 5, 7, 8])
    return root


@pytest.mark.parametrize("augment", [None, Augment(), Augment.realistic()])
def test_samples_are_consistent_with_their_ground_truth(data, augment):
    """De-normalised observed points lie on the GT-posed model, with and without augmentation."""
    objects = load_object_models(data / "models", 256)
    crops = load_or_build_crops(data, "train", min_px_visib=60, progress=False)
    ds = PoseDataset(crops, objects, n_obs=128, augment=augment, seed=1)
    assert len(ds) >= 6
    dense = load_object_models(data / "models", 2048, seed=5)
    for i in range(len(ds)):
        s = ds[i]
        assert s["points_obs"].shape == (128, 3) and s["points_model"].shape == (256, 3)
        obj = dense[int(s["obj_id"])]
        model_norm = obj.points_m / obj.diameter_m
        posed = model_norm @ s["R_gt"].double().numpy().T + s["t_gt_norm"].double().numpy()
        dist = cKDTree(posed).query(s["points_obs"].double().numpy())[0] * obj.diameter_m
        limit = 0.02 if augment is not None else 0.006  # metres; depth noise widens it
        assert np.median(dist) < limit, (i, np.median(dist))


def test_realistic_augmentation_bleeds_off_object_points_in(data):
    """Segmenter-like masks put points that are not on the object in front of the network (the
    confidence head must learn to ignore them); exact masks put none there."""
    objects = load_object_models(data / "models", 256)
    crops = load_or_build_crops(data, "train", min_px_visib=60, progress=False)
    dense = load_object_models(data / "models", 4096, seed=5)

    def off_object_share(augment):
        ds = PoseDataset(crops, objects, n_obs=128, augment=augment, seed=2)
        shares = []
        for i in range(len(ds)):
            s = ds[i]
            obj = dense[int(s["obj_id"])]
            posed = (obj.points_m / obj.diameter_m) @ s["R_gt"].double().numpy().T + s["t_gt_norm"].double().numpy()
            dist_m = cKDTree(posed).query(s["points_obs"].double().numpy())[0] * obj.diameter_m
            shares.append(np.mean(dist_m > 0.01))
        return np.array(shares)

    exact = off_object_share(None)
    realistic = off_object_share(Augment.masks_only())
    assert exact.max() < 0.02
    assert realistic.mean() > exact.mean() + 0.01 and realistic.max() > 0.05
    assert np.median(realistic) < 0.5  # the object still dominates


def test_crop_cache_is_reused_and_keyed_by_settings(data):
    a = load_or_build_crops(data, "val", min_px_visib=60, progress=False)
    b = load_or_build_crops(data, "val", min_px_visib=60, progress=False)
    c = load_or_build_crops(data, "val", min_px_visib=10_000, progress=False)
    assert len(a) == len(b) > 0 and len(c) < len(a)


def test_train_resume_and_evaluate_cli(data, tmp_path):
    run = tmp_path / "run"
    common = ["--threads", "1", "--log-every", "2", "--val-every", "4", "--val-samples", "8", "--batch-size", "4"]
    train_main(["--data", str(data), "--preset", "tiny", "--out", str(run), "--max-steps", "4", *common])
    for name in ("last.pt", "best.pt", "log.csv", "curve.png", "config.json"):
        assert (run / name).is_file()
    train_main(["--out", str(run), "--resume", "--max-steps", "6", *common])
    log = (run / "log.csv").read_text().splitlines()
    steps = [int(line.split(",")[1]) for line in log[1:] if line.startswith("train")]
    assert steps == [2, 4, 6]  # resumed at step 4, no step logged twice
    net, cfg, ckpt = load_model_checkpoint(run / "last.pt")
    assert ckpt["schedule"]["step"] == 6 and cfg.n_obs == 64
    # the run's TrainConfig, read back on resume (the schedule extended), in the checkpoint and config.json
    assert ckpt["train"]["batch_size"] == 4 and ckpt["train"]["max_steps"] == 6 and ckpt["train"]["val_every"] == 4
    assert ckpt["train"]["preset"] == "tiny" and ckpt["train"]["data"] == str(data)
    assert json.loads((run / "config.json").read_text())["train"] == ckpt["train"]
    with pytest.raises(SystemExit, match="lr=0.1"):  # a resumed run keeps what shaped it
        train_main(["--out", str(run), "--resume", "--lr", "0.1"])

    out = tmp_path / "eval"
    evaluate_main(
        [
            "--checkpoint",
            str(run / "last.pt"),
            "--data",
            str(data),
            "--split",
            "val",
            "--out",
            str(out),
            "--threads",
            "1",
        ]
    )
    md = (out / "metrics.md").read_text()
    assert "ADD(-S) < 0.1 d (%)" in md and "By visibility" in md and "Chamfer" in md
    assert (out / "results.csv").read_text().splitlines()[0] == HEADER
    results = read_results_csv(out / "results.csv")
    assert len(results) > 0 and all(np.allclose(r.R @ r.R.T, np.eye(3), atol=1e-5) for r in results)

    # the least-squares ablation on the same weights: the direct head dropped, every other weight kept
    lsq, lsq_cfg, _ = load_model_checkpoint(run / "last.pt", pose_head="lsq")
    assert lsq_cfg.pose_head == "lsq" and lsq.pose_head is None
    shared = {k: v for k, v in net.state_dict().items() if k in lsq.state_dict()}
    assert len(shared) == len(lsq.state_dict()) and all(torch.equal(v, lsq.state_dict()[k]) for k, v in shared.items())
    out_lsq = tmp_path / "eval_lsq"
    evaluate_main(
        [
            "--checkpoint",
            str(run / "last.pt"),
            "--data",
            str(data),
            "--split",
            "val",
            "--out",
            str(out_lsq),
            "--threads",
            "1",
            "--pose-head",
            "lsq",
        ]
    )
    summary = json.loads((out_lsq / "metrics.json").read_text())
    assert summary["model_config"]["pose_head"] == "lsq"
    assert summary["n_targets"] == json.loads((out / "metrics.json").read_text())["n_targets"]


@pytest.mark.parametrize("freeze", ["model_encoder", "model_backbone", "backbones"])
def test_a_frozen_model_side_keeps_the_init_weights_and_trains_the_rest(data, tmp_path, freeze):
    common = ["--data", str(data), "--preset", "tiny", "--threads", "1", "--batch-size", "4", "--val-split", ""]
    train_main([*common, "--out", str(tmp_path / "init"), "--max-steps", "2"])
    with pytest.raises(SystemExit, match="--init"):
        train_main([*common, "--out", str(tmp_path / "no_init"), "--max-steps", "1", "--freeze", freeze])
    run = tmp_path / "frozen"
    init = tmp_path / "init" / "last.pt"
    train_main([*common, "--out", str(run), "--max-steps", "3", "--init", str(init), "--freeze", freeze])
    before, _, _ = load_model_checkpoint(init)
    after, cfg, ckpt = load_model_checkpoint(run / "last.pt")
    assert ckpt["train"]["freeze"] == freeze
    modules = {
        "model_encoder": after.model_encoder_modules(),
        "model_backbone": [after.backbone_model],
        "backbones": [after.backbone_model, after.backbone_obs],
    }[freeze]
    kept_ids = {id(t) for m in modules for t in [*m.parameters(), *m.buffers()]}
    heads = {id(t) for m in after.model_encoder_modules()[1:] for t in m.parameters()}  # the FDA model halves
    b_state = before.state_dict()
    kept = changed = heads_changed = 0
    for name, v in after.state_dict(keep_vars=True).items():
        if id(v) in kept_ids:  # weights and batch-norm statistics of the frozen part: bit for bit the init's
            assert torch.equal(v, b_state[name]), name
            kept += 1
        elif v.is_floating_point() and not torch.equal(v, b_state[name]):
            changed += 1
            heads_changed += id(v) in heads
    assert kept > 10 and changed > 10
    assert (heads_changed > 0) == (freeze != "model_encoder")
    obs_backbone = {id(t) for t in after.backbone_obs.parameters()}
    obs_changed = [n for n, v in after.named_parameters() if id(v) in obs_backbone and not torch.equal(v, b_state[n])]
    assert bool(obs_changed) == (freeze != "backbones")
    # with the whole encoder frozen, the features the export caches for the service are the init's
    objects = load_object_models(data / "models", cfg.n_model, seed=0)
    o = objects[1]
    from dclpose.core.preprocess import normalise_model_points

    pts = torch.as_tensor(normalise_model_points(o.points_m, o.diameter_m), dtype=torch.float32)[None]
    col = torch.as_tensor(o.colors, dtype=torch.float32)[None]
    with torch.no_grad():
        same = torch.equal(before.eval().encode_model(pts, col), after.eval().encode_model(pts, col))
    assert same == (freeze == "model_encoder")


def test_a_fine_tune_with_fewer_refinement_iterations_trains_and_validates_with_them(data, tmp_path, monkeypatch):
    # `--set refine_iters=K` with `--init`: the refiner's weights are shared over iterations, so the init
    # loads as is; every forward, training and validation alike, runs K, and the checkpoint says K
    from dclpose.model.heads import Refiner
    from dclpose.model.network import DCLNet

    common = ["--data", str(data), "--preset", "tiny", "--threads", "1", "--batch-size", "4"]
    train_main([*common, "--val-split", "", "--out", str(tmp_path / "init"), "--max-steps", "1"])
    init = tmp_path / "init" / "last.pt"
    before, init_cfg, _ = load_model_checkpoint(init)
    assert init_cfg.refine_iters == 2
    calls: list[tuple[str, bool]] = []  # (what, was the network training?) per network / refiner call
    for cls, what in ((Refiner, "refiner"), (DCLNet, "network")):
        method = "forward" if cls is Refiner else "forward_with_model_features"

        def spy(self, *a, _f=getattr(cls, method), _w=what, **k):
            calls.append((_w, self.training))
            return _f(self, *a, **k)

        monkeypatch.setattr(cls, method, spy)
    run = tmp_path / "k1"
    val = ["--val-split", "val", "--val-every", "100", "--val-samples", "4"]
    train_main([*common, *val, "--out", str(run), "--max-steps", "3", "--init", str(init), "--set", "refine_iters=1"])
    assert calls.count(("network", True)) == 3 and calls.count(("refiner", True)) == 3  # 3 steps, 1 iteration each
    n_val = calls.count(("network", False))
    assert n_val > 0 and calls.count(("refiner", False)) == n_val  # validation: one iteration as well
    after, cfg, _ = load_model_checkpoint(run / "last.pt")
    assert cfg.refine_iters == 1 and after.refine_iters == 1  # exported, and evaluated, with one
    b = before.state_dict()
    assert any(not torch.equal(v, b[n]) for n, v in after.state_dict().items() if n.startswith("refiner."))


def test_schedule_warms_up_decays_and_follows_a_time_budget():
    from dclpose.model.train import lr_at

    assert lr_at(0, 1000, 1e-3, warmup=100) == pytest.approx(1e-5)
    assert lr_at(100, 1000, 1e-3, warmup=100) == pytest.approx(1e-3)
    assert lr_at(1000, 1000, 1e-3, warmup=100) == pytest.approx(5e-5)
    # a run that used its whole time budget at step 300 of 1000 ends annealed all the same
    assert lr_at(300, 1000, 1e-3, warmup=100, time_fraction=1.0) == pytest.approx(5e-5)
    assert lr_at(300, 1000, 1e-3, warmup=100, time_fraction=0.1) == lr_at(300, 1000, 1e-3, warmup=100)


def test_fp16_release_loads_back_and_keeps_the_poses(tmp_path):
    from dclpose.model.checkpoint import load_checkpoint, save_checkpoint
    from dclpose.model.config import DCLConfig, TrainConfig
    from dclpose.model.network import DCLNet
    from dclpose.model.release import release

    torch.manual_seed(0)
    cfg = DCLConfig.tiny()
    net = DCLNet(cfg).eval()
    opt = torch.optim.Adam(net.parameters())
    train = TrainConfig(data="data/x", preset="tiny", lr=5e-4)
    save_checkpoint(tmp_path / "full.pt", net, cfg, train=train, schedule={"step": 1}, optimizer=opt)
    path = release(tmp_path / "full.pt", tmp_path / "rel", command="python -m dclpose.model.train ...")
    assert path.stat().st_size < (tmp_path / "full.pt").stat().st_size
    stored = load_checkpoint(path)
    assert all(v.dtype == torch.float16 for v in stored["model"].values() if v.is_floating_point())
    assert "optimizer" not in stored and stored["schedule"] == {"step": 1} and stored["train"] == train.to_dict()
    assert json.loads((tmp_path / "rel" / "model_card.json").read_text())["train"]["lr"] == 5e-4
    back, cfg_back, _ = load_model_checkpoint(path)
    assert cfg_back == cfg
    g = torch.Generator().manual_seed(1)
    x = [torch.rand(2, 64, 3, generator=g) - 0.5, torch.rand(2, 64, 3, generator=g)] * 2
    with torch.no_grad():
        a, b = net(*x), back(*x)
    from dclpose.model.geometry import geodesic_angle

    assert torch.rad2deg(geodesic_angle(a["R"], b["R"])).max() < 0.5  # fp16 weights of a random net
    assert (a["t_norm"] - b["t_norm"]).abs().max() < 5e-3


def test_evaluation_through_onnxruntime_equals_torch(data, tmp_path):
    """The exported artefacts, evaluated by the same code, give the torch figures (issue: 0.2 AUC)."""
    import json

    from dclpose.export.pipeline import export_artifacts
    from dclpose.model.checkpoint import save_checkpoint
    from dclpose.model.config import DCLConfig
    from dclpose.model.network import DCLNet

    torch.manual_seed(0)
    cfg = DCLConfig.tiny()
    net = DCLNet(cfg).eval()
    save_checkpoint(tmp_path / "tiny.pt", net, cfg, schedule={"step": 0})
    export_artifacts(tmp_path / "tiny.pt", data / "models", tmp_path / "art", parity_batches=(1,))
    means = []
    for src in (["--checkpoint", str(tmp_path / "tiny.pt")], ["--artifacts", str(tmp_path / "art")]):
        out = tmp_path / ("ev" + src[0])
        evaluate_main([*src, "--data", str(data), "--split", "val", "--out", str(out), "--threads", "1"])
        means.append(json.loads((out / "metrics.json").read_text())["mean"])
    assert means[0]["n"] == means[1]["n"] > 0
    assert abs(means[0]["adds_auc"] - means[1]["adds_auc"]) < 0.2
    assert abs(means[0]["re_mean_deg"] - means[1]["re_mean_deg"]) < 0.1


def test_a_run_from_before_the_checkpoint_format_resumes(data, tmp_path):
    """A format-1 last.pt (the argparse namespace as ``args``, no --augment / --val-masks yet) resumes
    with the options it recorded and is written back in the current format."""
    from dclpose.model.checkpoint import FORMAT_VERSION, load_checkpoint
    from dclpose.model.config import DCLConfig
    from dclpose.model.network import DCLNet

    torch.manual_seed(0)
    cfg = DCLConfig.tiny()
    net = DCLNet(cfg)
    run = tmp_path / "old_run"
    run.mkdir()
    args = {
        "data": str(data),
        "train_split": "train",
        "val_split": "",
        "val_samples": 8,
        "preset": "tiny",
        "set": [],
        "out": str(run),
        "resume": False,
        "batch_size": 4,
        "lr": 0.002,
        "epochs": 50.0,
        "max_minutes": None,
        "max_steps": 2,
        "bf16": False,
        "threads": 1,
        "log_every": 1,
        "val_every": 1000,
        "seed": 3,
        "no_augment": False,
        "init": None,
    }
    torch.save(
        {
            "config": cfg.to_dict(),
            "model": net.state_dict(),
            "optimizer": torch.optim.Adam(net.parameters()).state_dict(),
            "schedule": {"step": 2, "samples": 8, "best": -1.0, "elapsed_s": 1.0},
            "args": args,
        },
        run / "last.pt",
    )
    train_main(["--out", str(run), "--resume", "--max-steps", "4", "--threads", "1", "--log-every", "1"])
    ckpt = load_checkpoint(run / "last.pt")
    assert ckpt["format"] == FORMAT_VERSION and "args" not in ckpt
    assert ckpt["schedule"]["step"] == 4 and ckpt["schedule"]["samples"] == 8 + 2 * 4
    t = ckpt["train"]
    assert (t["lr"], t["batch_size"], t["seed"], t["val_split"], t["max_steps"]) == (0.002, 4, 3, "", 4)
    assert t["augment"] == "classic" and t["val_masks"] == "exact"  # what those runs trained with


def test_an_unreadable_crop_cache_is_rebuilt(tmp_path, monkeypatch):
    # a cache pickled by another layout of the package (module path gone) must be rebuilt, not fatal
    import pickle

    from dclpose.model import crops as C

    built = []
    monkeypatch.setattr(C, "extract_crops", lambda root, split, **kw: built.append(split) or ["crop"])
    cache = tmp_path / "test" / "crops_cache.pkl"
    cache.parent.mkdir()
    # a pickle that references a module that does not exist (what `model.crops.Crop` became)
    cache.write_bytes(b"cno_such_mod\nCls\n.")  # protocol 0: GLOBAL no_such_mod.Cls
    with pytest.raises(ModuleNotFoundError):
        pickle.loads(cache.read_bytes())
    assert C.load_or_build_crops(tmp_path, "test") == ["crop"] and built == ["test"]
    assert C.load_or_build_crops(tmp_path, "test") == ["crop"] and built == ["test"]  # now from the new cache


def test_the_throughput_bench_freezes_as_training_does():
    from dclpose.model.config import DCLConfig
    from dclpose.model.network import DCLNet
    from tests.bench_support import load_bench

    bench = load_bench("train_throughput")
    cfg = DCLConfig.tiny()
    net = DCLNet(cfg).train()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    backbone = {f"backbone_model.{k}" for k in net.backbone_model.state_dict()}
    heads = {f"{n}.{k}" for n in ("p2p.key", "c2c.query") for k in net.get_submodule(n).state_dict()}
    obs = {f"backbone_obs.{k}" for k in net.backbone_obs.state_dict()}
    cases = (
        ("backbones", backbone | obs),
        ("model_encoder", backbone | heads),
        ("model_backbone", backbone),
        ("none", set()),
    )
    for freeze, kept in cases:
        before = {k: v.clone() for k, v in net.state_dict().items()}
        assert bench.time_steps(net, opt, cfg, bench.make_batch(cfg, 2), 1, bf16=False, freeze=freeze) > 0
        after = net.state_dict()
        moved = {k for k in after if after[k].is_floating_point() and not torch.equal(after[k], before[k])}
        assert not moved & kept, (freeze, moved & kept)
        assert {k for k, v in after.items() if v.is_floating_point()} - kept == moved, freeze  # the rest all trains
