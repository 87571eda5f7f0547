"""Export of the tiny model through the CLI: ONNX full check, parity (batch 1 and 8, physical
tolerances), manifest hashes, the export-time feature cache, int8 quantisation and FLOP counts.

One export per module (~15 s on one busy core); every test reads the same artefact folder or a copy.
"""

import json
import shutil

import numpy as np
import onnx
import pytest
import torch
from bench_support import load_bench
from test_feature_cache import write_models

from dclpose.core.artifacts import ArtifactError, read_manifest, sha256_file, verify_files, write_manifest
from dclpose.core.bop.models import model_path, read_models_info
from dclpose.core.feature_cache import FeatureCache, mesh_sha256, read_features
from dclpose.core.rotations import random_rotations
from dclpose.export import cli
from dclpose.export.flops import graph_flops, node_flops
from dclpose.export.graphs import (
    ENCODER_INPUTS,
    ENCODER_OUTPUTS,
    POSE_INPUTS,
    POSE_OUTPUTS,
    check_exportable,
    check_onnx,
    fold_batchnorm,
)
from dclpose.export.parity import ParityError, Tolerances, check_parity, rotation_error_deg
from dclpose.export.pipeline import export_artifacts
from dclpose.export.quantize import quantize_pose, select_largest_nodes, synthetic_calibration
from dclpose.export.runtime import export_network
from dclpose.model.checkpoint import load_model_checkpoint, save_checkpoint
from dclpose.model.config import DCLConfig
from dclpose.model.network import DCLNet
from dclpose.runtime.loading import load_network
from dclpose.runtime.sessions import SessionConfig

TOL = Tolerances()  # R 0.01 deg, t 0.01 mm, confidences 1e-4


ORT_FP32 = SessionConfig(threads=1, backend="onnxruntime", precision="fp32")  # what parity is defined on


def tiny_checkpoint(path, seed=0):
    """A random-init tiny DCLNet with non-trivial BatchNorm statistics (so folding matters)."""
    torch.manual_seed(seed)
    cfg = DCLConfig.tiny()
    net = DCLNet(cfg)
    for m in net.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.running_mean.normal_(0, 0.2)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.normal_(0, 0.1)
    return save_checkpoint(path, net, cfg, schedule={"step": 0})


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("export")
    models = write_models(root / "models")
    ckpt = tiny_checkpoint(root / "tiny.pt")
    rc = cli.main(["--checkpoint", str(ckpt), "--models", str(models), "--out", str(root / "art"), "-q"])
    assert rc == 0
    net, _, _ = load_model_checkpoint(ckpt)
    return {
        "root": root,
        "models": models,
        "ckpt": ckpt,
        "art": root / "art",
        "net": net,
        "manifest": read_manifest(root / "art"),
    }


def test_graphs_pass_the_full_onnx_check_with_the_contract(exported):
    m = exported["manifest"]
    enc, pose = check_onnx(m.path(m.encoder_file)), check_onnx(m.path(m.pose_files["fp32"]))
    C = m.model_feature_dim
    assert enc["opset"] == pose["opset"] == m.opset == 18
    assert list(enc["inputs"]) == list(ENCODER_INPUTS) and list(enc["outputs"]) == list(ENCODER_OUTPUTS)
    assert list(pose["inputs"]) == list(POSE_INPUTS) and list(pose["outputs"]) == list(POSE_OUTPUTS)
    assert enc["outputs"]["model_features"] == ["batch", m.n_model, C]
    assert pose["inputs"] == {
        "points_obs": ["batch", m.n_obs, 3],
        "colors_obs": ["batch", m.n_obs, 3],
        "model_features": ["batch", m.n_model, C],
        "points_model": ["batch", m.n_model, 3],
    }
    assert pose["outputs"] == {
        "R": ["batch", 3, 3],
        "t_norm": ["batch", 3],
        "conf_obs": ["batch", m.n_obs],
        "pose_confidence": ["batch"],
    }
    for g in (enc, pose):
        assert "BatchNormalization" not in g["op_counts"]
    for f in (m.encoder_file, m.pose_files["fp32"]):
        graph = onnx.load(str(m.path(f))).graph
        assert all(i.type.tensor_type.elem_type == onnx.TensorProto.FLOAT for i in [*graph.input, *graph.output])


def test_parity_recorded_at_export_passes(exported):
    parity = exported["manifest"].extra["parity"]["fp32"]
    assert parity["passed"], parity
    assert {(r["case"], r["batch"]) for r in parity["rows"]} == {(c, b) for c in ("fixed", "random") for b in (1, 8)}
    assert parity["tolerances"] == {"R_deg": 0.01, "t_mm": 0.01, "conf_obs": 1e-4, "pose_confidence": 1e-4}


def test_parity_batch_1_and_8(exported):
    m, net = exported["manifest"], exported["net"]
    entries = [read_features(m.path(e["file"])) for e in m.objects.values()]
    report = check_parity(
        net,
        m.path(m.encoder_file),
        m.path(m.pose_files["fp32"]),
        diameter_m=0.15,
        batches=(1, 8),
        model_clouds=[(e.points_norm, e.colors) for e in entries],
        seed=7,
    )
    print(report.format_table())
    report.raise_if_failed()
    for r in report.rows:
        assert r["R_deg"] <= TOL.R_deg and r["t_mm"] <= TOL.t_mm
        assert r["conf_obs"] <= TOL.conf_obs and r["pose_confidence"] <= TOL.pose_confidence


def test_parity_detects_a_different_network(exported):
    m = exported["manifest"]
    other, _, _ = load_model_checkpoint(tiny_checkpoint(exported["root"] / "other.pt", seed=1))
    report = check_parity(other, m.path(m.encoder_file), m.path(m.pose_files["fp32"]), batches=(1,), cases=("random",))
    assert not report.passed and report.failures
    with pytest.raises(ParityError):
        report.raise_if_failed()


def test_served_chain_matches_torch_on_cached_features(exported):
    """The service's path: cached npz features + points -> pose.onnx, at batch 3 (dynamic axis)."""
    m, net = exported["manifest"], exported["net"]
    e = read_features(m.path(m.objects[5]["file"]))
    rng = np.random.default_rng(0)
    R = random_rotations(3, rng)
    obs = np.stack([(e.points_norm @ r.T)[rng.choice(m.n_model, m.n_obs)] for r in R]).astype(np.float32)
    obs -= obs.mean(1, keepdims=True)
    cols = np.repeat(e.colors[None, : m.n_obs], 3, 0)
    network = load_network(m, ORT_FP32)  # the served graphs
    got = network.pose(obs, cols, np.repeat(e.features[None], 3, 0), np.repeat(e.points_norm[None], 3, 0))
    with torch.no_grad():
        pm = torch.from_numpy(np.repeat(e.points_norm[None], 3, 0))
        ref = net(torch.from_numpy(obs), torch.from_numpy(cols), pm, torch.from_numpy(np.repeat(e.colors[None], 3, 0)))
    assert rotation_error_deg(got["R"], ref["R"].numpy()).max() < TOL.R_deg
    assert np.abs(got["t_norm"] - ref["t_norm"].numpy()).max() * e.diameter_m * 1000 < TOL.t_mm
    np.testing.assert_allclose(got["conf_obs"], ref["conf_obs"].numpy(), atol=TOL.conf_obs)
    np.testing.assert_allclose(got["pose_confidence"], ref["pose_confidence"].numpy(), atol=TOL.pose_confidence)


def test_manifest_contents(exported):
    m = exported["manifest"]
    assert m.format_version == 1
    assert m.model_version == f"dclnet-tiny-{m.files['pose.onnx'][:12]}"
    assert m.config == DCLConfig.tiny().to_dict()
    assert (m.n_obs, m.n_model, m.grid, m.model_feature_dim) == (64, 64, 8, exported["net"].model_feature_dim)
    assert m.pose_files == {"fp32": "pose.onnx"} and m.encoder_file == "object_encoder.onnx"
    assert set(m.files) == {"object_encoder.onnx", "pose.onnx"}
    assert m.color_mean == tuple(DCLConfig.tiny().color_mean)
    assert sorted(m.objects) == [1, 5] and m.sampling_seed == 0
    assert m.models_info == {
        "file": "models/models_info.json",
        "sha256": sha256_file(m.path("models/models_info.json")),
    }
    for oid, e in m.objects.items():
        assert e["file"] == f"features/obj_{oid:06d}.npz"
        assert e["sha256"] == sha256_file(m.path(e["file"]))
        assert e["mesh_sha256"] == mesh_sha256(model_path(exported["models"], oid))
    ex = m.extra
    assert {"torch", "onnx", "onnxruntime", "numpy", "python"} <= set(ex["versions"])
    assert "git_commit" in ex and ex["created_utc"].endswith("+00:00")
    assert ex["checkpoint"]["sha256"] == sha256_file(exported["ckpt"])
    assert not list(exported["root"].glob(".art.*"))  # no staging folder left


def test_verify_files_detects_tampering(exported, tmp_path):
    art = tmp_path / "art"
    shutil.copytree(exported["art"], art)
    m = read_manifest(art)
    verify_files(m, include_features=True)
    data = bytearray(m.path("pose.onnx").read_bytes())
    data[len(data) // 2] ^= 0x01
    m.path("pose.onnx").write_bytes(bytes(data))
    with pytest.raises(ArtifactError, match="pose.onnx"):
        verify_files(m)
    m.path("object_encoder.onnx").unlink()
    with pytest.raises(ArtifactError, match="object_encoder.onnx"):
        verify_files(m)


def test_model_version_must_name_the_pose_graph(exported, tmp_path):
    # a manifest edited to claim another model_version is refused; the exported one names pose.onnx
    import dataclasses

    m = read_manifest(exported["art"])
    assert m.model_version.endswith("-" + m.files["pose.onnx"][:12])
    verify_files(m)
    forged = dataclasses.replace(m, model_version="dclnet-tiny-000000000000")
    with pytest.raises(ArtifactError, match="does not name pose.onnx"):
        verify_files(forged)


def test_read_manifest_errors(exported, tmp_path):
    with pytest.raises(ArtifactError, match="not found"):
        read_manifest(tmp_path / "nowhere")
    with pytest.raises(ArtifactError, match="no manifest.json"):
        read_manifest(tmp_path)
    raw = json.loads((exported["art"] / "manifest.json").read_text())
    for patch, msg in (
        (None, "invalid JSON"),
        ({"format_version": 2}, "format_version"),
        ({"pose_files": {"int8": "pose.onnx"}}, "fp32"),
        ({"n_obs": "64"}, "n_obs"),
    ):
        text = "{not json" if patch is None else json.dumps({**raw, **patch})
        (tmp_path / "manifest.json").write_text(text)
        with pytest.raises(ArtifactError, match=msg):
            read_manifest(tmp_path)


def test_write_manifest_round_trip(exported, tmp_path):
    m = exported["manifest"]
    write_manifest(tmp_path, m)
    again = read_manifest(tmp_path)
    assert again.to_json_dict() == m.to_json_dict() and again.root == tmp_path
    with pytest.raises(ArtifactError, match="outside"):
        m.path("../secret")


def test_export_time_features_equal_ensure(exported, tmp_path):
    """Serving re-derives the exported features: ensure() says ok, and a rebuild is identical."""
    m, models = exported["manifest"], exported["models"]
    feats = tmp_path / "features"
    shutil.copytree(m.path(m.features_dir), feats)
    network = export_network(
        m.path(m.encoder_file), m.path(m.pose_files["fp32"]), m.n_obs, m.n_model, m.model_feature_dim
    )
    cache = FeatureCache(feats, m.encoder_sha256, network.encode, m.n_model, m.sampling_seed)
    infos = read_models_info(models / "models_info.json")
    for oid in m.objects:
        exported_entry = read_features(m.path(m.objects[oid]["file"]))
        entry, tag = cache.ensure(oid, model_path(models, oid), infos[oid])
        assert tag == "ok"
        np.testing.assert_array_equal(entry.features, exported_entry.features)
        cache.path(oid).unlink()
        entry, tag = cache.ensure(oid, model_path(models, oid), infos[oid])
        assert tag == "rebuilt:missing"
        np.testing.assert_allclose(entry.features, exported_entry.features, atol=1e-6)
        np.testing.assert_array_equal(entry.points_m, exported_entry.points_m)


def test_export_refuses_existing_folder_and_lsq(exported, tmp_path):
    with pytest.raises(FileExistsError):
        export_artifacts(exported["ckpt"], exported["models"], exported["art"])
    with pytest.raises(ValueError, match="SVD"):
        check_exportable(DCLNet(DCLConfig.tiny(pose_head="lsq")))
    with pytest.raises(ValueError, match="not in"):
        export_artifacts(exported["ckpt"], exported["models"], tmp_path / "x", obj_ids=[99])


def test_fold_batchnorm_keeps_outputs():
    torch.manual_seed(0)
    net = DCLNet(DCLConfig.tiny()).eval()
    for m in net.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.running_mean.normal_(0, 0.3)
            m.running_var.uniform_(0.5, 2.0)
    folded = fold_batchnorm(net)
    x = [torch.rand(2, 64, 3) - 0.5, torch.rand(2, 64, 3), torch.rand(2, 64, 3) - 0.5, torch.rand(2, 64, 3)]
    with torch.no_grad():
        a, b = net(*x), folded(*x)
    torch.testing.assert_close(b["R"], a["R"], atol=1e-5, rtol=0)
    torch.testing.assert_close(b["conf_obs"], a["conf_obs"], atol=1e-5, rtol=0)
    assert folded.n_folded_batchnorms > 0 and not net.training


def test_flops_scale_with_batch(exported):
    pose = exported["manifest"].path("pose.onnx")
    counted, unknown = node_flops(pose, batch=1)
    assert not unknown and counted
    assert graph_flops(pose, batch=8) == pytest.approx(8 * graph_flops(pose, batch=1), rel=1e-9)


def test_fewer_refinement_iterations_are_exported_with_parity(exported, tmp_path, capsys):
    """--refine-iters K unrolls K of the trained iterations: the graph equals the torch network with
    K (export's parity is strict), is cheaper by whole iterations, answers differently from the
    trained number, and is recorded; more than were trained is refused and writes nothing."""
    trained = exported["net"].refine_iters
    assert trained >= 1
    out = tmp_path / "k0"
    rc = cli.main(
        ["--checkpoint", str(exported["ckpt"]), "--models", str(exported["models"]), "--out", str(out)]
        + ["--refine-iters", "0", "-q"]
    )
    assert rc == 0
    m = read_manifest(out)
    assert m.extra["refine_iters"] == 0 and exported["manifest"].extra["refine_iters"] == trained
    assert m.extra["parity"]["fp32"]["passed"]
    assert graph_flops(m.path("pose.onnx"), batch=1) < graph_flops(exported["manifest"].path("pose.onnx"), batch=1)
    assert m.model_version != exported["manifest"].model_version  # another pose graph, another version
    e = read_features(m.path(m.objects[5]["file"]))
    rng = np.random.default_rng(1)
    obs = (e.points_norm @ random_rotations(1, rng)[0].T)[rng.choice(m.n_model, m.n_obs)].astype(np.float32)
    obs -= obs.mean(0)
    args = (obs[None], e.colors[None, : m.n_obs], e.features[None], e.points_norm[None])
    poses = []
    for man in (m, exported["manifest"]):
        poses.append(load_network(man, ORT_FP32).pose(*args)["R"])
    assert rotation_error_deg(poses[0], poses[1]).max() > TOL.R_deg  # the refiner did move the pose
    # bench/graph_ab.py times the two side by side: one row per folder, the first its own reference
    capsys.readouterr()
    load_bench("graph_ab").main(
        [str(exported["art"]), str(out), "--threads", "1", "--reps", "3", "--warmup", "1"]
        + ["--json", str(tmp_path / "ab.json")]
    )
    table = [line for line in capsys.readouterr().out.splitlines() if line.startswith(f"| {exported['art']}")]
    rows = json.loads((tmp_path / "ab.json").read_text())["rows"]
    assert len(table) == 1 and [r["refine_iters"] for r in rows] == [trained, 0]
    assert rows[0]["ratio"] == 1.0 and rows[1]["gflop_per_sample"] < rows[0]["gflop_per_sample"]
    assert all(r["median_ms"] > 0 and r["batch"] == 1 for r in rows)
    rc = cli.main(
        [
            "--checkpoint",
            str(exported["ckpt"]),
            "--models",
            str(exported["models"]),
            "--out",
            str(tmp_path / "too_many"),
            "--refine-iters",
            str(trained + 1),
            "-q",
        ]
    )
    assert rc == 2 and not (tmp_path / "too_many").exists()
    assert f"refine_iters must be 0..{trained}" in capsys.readouterr().err


@pytest.mark.parametrize("mode", ["full", "largest"])
def test_int8_quantisation_runs(exported, tmp_path, mode):
    m = exported["manifest"]
    entries = [read_features(m.path(e["file"])) for e in m.objects.values()]
    calib = synthetic_calibration(entries, m.n_obs, n_samples=8)
    out = tmp_path / f"pose_{mode}.onnx"
    info = quantize_pose(m.path("pose.onnx"), out, calib, mode=mode, coverage=0.8)
    summary = check_onnx(out)
    assert summary["op_counts"].get("QuantizeLinear", 0) > 0
    assert list(summary["inputs"]) == list(POSE_INPUTS) and list(summary["outputs"]) == list(POSE_OUTPUTS)
    if mode == "largest":
        names, frac = select_largest_nodes(onnx.load(str(m.path("pose.onnx"))), 0.8)
        assert frac >= 0.8 and info.nodes_quantized == len(names) and info.flops_fraction == pytest.approx(frac)
    report = check_parity(
        exported["net"],
        m.path(m.encoder_file),
        out,
        batches=(1, 8),
        model_clouds=[(e.points_norm, e.colors) for e in entries],
    )
    for r in report.rows:  # int8 is not held to the fp32 tolerances; only sanity here
        assert np.isfinite(r["R_deg"]) and r["conf_obs"] < 0.1


def test_models_info_hash_and_manifests_without_it(exported, tmp_path):
    from dclpose.core.artifacts import check_models_info

    art = tmp_path / "art"
    shutil.copytree(exported["art"], art)
    m = read_manifest(art)
    info = art / "models" / "models_info.json"
    assert check_models_info(m, info) == "ok"
    assert check_models_info(m, exported["models"] / "models_info.json") == "external"
    info.write_text(info.read_text().replace("{", "{ ", 1))
    with pytest.raises(ArtifactError, match="models_info.json"):
        check_models_info(m, info)
    raw = json.loads((art / "manifest.json").read_text())
    del raw["models_info"]  # a manifest written before the key existed
    (art / "manifest.json").write_text(json.dumps(raw))
    old = read_manifest(art)
    assert old.models_info is None and "models_info" not in old.to_json_dict()
    assert check_models_info(old, info) == "unverified"
    raw["models_info"] = "abc"
    (art / "manifest.json").write_text(json.dumps(raw))
    with pytest.raises(ArtifactError, match="models_info"):
        read_manifest(art)
