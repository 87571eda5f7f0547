"""End to end: export a tiny random-init model on a rendered BOP scene, serve it with a real
uvicorn on 127.0.0.1, and check the HTTP answer against the torch network on the same inputs.

torch is used here only (the service never imports it). One export + one render per module.
"""

import json
from dataclasses import replace

import httpx
import numpy as np
import pytest
import torch
from clients_support import ThreadServer, wait_ready

from dclpose.core.bop.scene import BopScene
from dclpose.core.feature_cache import feature_path, read_features
from dclpose.core.imageio import encode_depth, encode_mask, encode_rgb
from dclpose.core.preprocess import preprocess_crop
from dclpose.export.parity import rotation_error_deg  # chord-based: exact far below 0.01 deg
from dclpose.export.pipeline import export_artifacts
from dclpose.model.config import DCLConfig
from dclpose.model.network import DCLNet
from dclpose.model.train import load_model_checkpoint
from dclpose.service.main import create_app
from dclpose.service.settings import Settings
from dclpose.synth.cli import generate
from dclpose.synth.scenes import SceneConfig

SCENE = replace(
    SceneConfig(),
    width=160,
    height=120,
    frames_per_scene=1,
    objects_per_scene=(3, 3),
    distractors_per_scene=(0, 0),
    distance_m=(0.35, 0.45),
)
OBJ_IDS = [1, 5, 7]
MIN_PX = 60


@pytest.fixture(scope="module")
def artefacts(tmp_path_factory):
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("e2e")
    generate(root, "test", 1, SCENE, seed=2, workers=1, progress=False, obj_ids=OBJ_IDS)
    torch.manual_seed(0)
    cfg = DCLConfig.tiny()
    ckpt = root / "tiny.pt"
    torch.save(
        {
            "config": cfg.to_dict(),
            "model": DCLNet(cfg).state_dict(),
            "args": {"preset": "tiny"},
            "schedule": {"step": 0},
        },
        ckpt,
    )
    export_artifacts(ckpt, root / "models", root / "art", parity_batches=(1,), threads=1)
    return root


@pytest.fixture(scope="module")
def server(artefacts):
    settings = Settings(
        model_dir=artefacts / "art",
        models_dir=artefacts / "models",
        onboard_dir=artefacts / "onboarded",
        threads=1,
        log_format="text",
        # the answers are compared with the torch network's own poses: the rotation search, which
        # re-answers this tiny model's poor poses where another rotation fits better, is off
        hypotheses="off",
    )
    with ThreadServer(create_app(settings)) as srv:
        wait_ready(srv.url, timeout_s=30)
        yield srv.url


def frame_request(root):
    scene = BopScene(root / "test" / "000000")
    im = scene.im_ids()[0]
    cam = scene.camera(im)
    rgb, depth = scene.rgb(im), scene.depth_raw(im)
    targets, masks, files = [], {}, {}
    for k, gt in enumerate(scene.gt(im)):
        m = scene.mask_visib(im, k)
        if m.sum() < MIN_PX or gt.obj_id in [t["object_id"] for t in targets]:
            continue
        name = f"mask_{k}"
        targets.append({"object_id": gt.obj_id, "mask": name})
        masks[name] = m
        files[name] = (f"{name}.png", encode_mask(m), "image/png")
    assert len(targets) >= 2, "the rendered frame should show at least two objects"
    request = {
        "K": cam.K.reshape(-1).tolist(),
        "depth_unit": "scaled",
        "depth_scale_mm": cam.depth_scale_mm,
        "targets": targets,
        "options": {"t_unit": "mm", "seed": 7},
    }
    files.update(
        {
            "request": (None, json.dumps(request), "application/json"),
            "rgb": ("rgb.png", encode_rgb(rgb), "image/png"),
            "depth": ("depth.png", encode_depth(depth), "image/png"),
        }
    )
    return files, (rgb, depth, cam, masks, targets)


@torch.no_grad()
def torch_pose(root, rgb, depth, cam, mask, obj_id, seed):
    net, cfg, _ = load_model_checkpoint(root / "tiny.pt")
    obj = read_features(feature_path(root / "art" / "features", obj_id))
    cloud = preprocess_crop(rgb, depth, cam.depth_scale_mm, mask, cam.K, obj.diameter_m, cfg.n_obs, seed=seed)
    out = net(
        torch.from_numpy(cloud.points_norm[None]),
        torch.from_numpy(cloud.colors[None]),
        torch.from_numpy(obj.points_norm[None]),
        torch.from_numpy(obj.colors[None]),
    )
    R = out["R"][0].double().numpy()
    t_m = cloud.centre_m + obj.diameter_m * out["t_norm"][0].double().numpy()
    return R, t_m, float(out["pose_confidence"][0])


def test_service_answers_a_rendered_frame_like_the_torch_model(server, artefacts):
    files, (rgb, depth, cam, masks, targets) = frame_request(artefacts)
    with httpx.Client(base_url=server, timeout=30) as c:
        r = c.post("/v1/pose", files=files, headers={"X-Request-ID": "e2e-1"})
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["request_id"] == "e2e-1" and body["model_version"].startswith("dclnet-tiny-")
        assert len(body["results"]) == len(targets)
        for res, t in zip(body["results"], targets):
            R_ref, t_ref_m, conf_ref = torch_pose(artefacts, rgb, depth, cam, masks[t["mask"]], t["object_id"], 7)
            R = np.asarray(res["R"])
            assert res["object_id"] == t["object_id"] and res["t_unit"] == "mm"
            # the ICP's guard rails refuse the tiny model's poses (so the answer is the network's)
            assert res["refinement"]["icp"]["applied"] is False
            assert res["refinement"]["hypotheses"]["reason"] == "disabled"
            assert rotation_error_deg(R, R_ref)[0] < 0.01
            assert np.abs(np.asarray(res["t"]) - t_ref_m * 1000).max() < 0.01
            assert res["confidence"] == pytest.approx(conf_ref, abs=1e-4)
            assert 0.0 <= res["fit_score"] <= 1.0 and res["n_points"] >= MIN_PX

        objs = c.get("/v1/objects").json()["objects"]
        assert [o["object_id"] for o in objs] == OBJ_IDS and all(o["cache_status"] == "ok" for o in objs)
        lines = [line for line in c.get("/metrics").text.splitlines() if line.startswith("pose_http_requests_total{")]
        assert sum(all(p in line for p in ('route="/v1/pose"', 'method="POST"', 'status="200"')) for line in lines) == 1


def test_service_rebuilds_a_stale_cache_entry_at_start(artefacts, tmp_path, caplog):
    """A feature file from another encoder is rebuilt with this one, and logged, before ready."""
    import shutil

    from fastapi.testclient import TestClient

    from dclpose.core.feature_cache import write_features

    art = tmp_path / "art"
    shutil.copytree(artefacts / "art", art)
    path = feature_path(art / "features", 5)
    write_features(path, replace(read_features(path), encoder_sha256="0" * 64))
    app = create_app(Settings(model_dir=art, models_dir=artefacts / "models", threads=1, load_in_background=False))
    with TestClient(app) as c:
        assert c.get("/readyz").status_code == 200
        assert c.get("/v1/objects/5").json()["cache_status"] == "rebuilt:stale_encoder"
    assert read_features(path).encoder_sha256 != "0" * 64
    assert any("object 5: feature cache rebuilt:stale_encoder" in r.getMessage() for r in caplog.records)


def test_service_refuses_tampered_graphs(artefacts, tmp_path):
    import shutil

    from fastapi.testclient import TestClient

    art = tmp_path / "art"
    shutil.copytree(artefacts / "art", art)
    with open(art / "pose.onnx", "ab") as f:
        f.write(b"\0")
    app = create_app(Settings(model_dir=art, threads=1, load_in_background=False))
    with TestClient(app) as c:
        r = c.get("/readyz")
        assert r.status_code == 503 and "sha256" in r.json()["detail"]
        assert c.get("/livez").status_code == 200


def test_a_corrupt_cache_entry_without_its_mesh_leaves_that_object_unavailable(artefacts, tmp_path):
    import shutil

    from fastapi.testclient import TestClient

    art = tmp_path / "art"
    shutil.copytree(artefacts / "art", art)
    shutil.rmtree(art / "models")  # the export's copy of the meshes: without it nothing can rebuild
    path = feature_path(art / "features", 7)
    path.write_bytes(path.read_bytes()[:-100])
    app = create_app(Settings(model_dir=art, threads=1, load_in_background=False))  # no models folder
    with TestClient(app) as c:
        assert c.get("/readyz").status_code == 200
        objs = {o["object_id"]: o for o in c.get("/v1/objects").json()["objects"]}
        assert objs[7]["cache_status"] == "corrupt" and not objs[7]["available"]
        assert objs[1]["available"] and objs[1]["symmetries"] is None
        files, _ = frame_request(artefacts)
        request = json.loads(files["request"][1])
        request["targets"] = [{"object_id": 7, "mask": request["targets"][0]["mask"]}]
        files["request"] = (None, json.dumps(request), "application/json")
        r = c.post("/v1/pose", files=files)
        assert r.status_code == 503 and r.json()["code"] == "object_unavailable"


def test_the_artefact_folder_carries_its_models_so_a_corrupt_entry_is_rebuilt(artefacts, tmp_path):
    import shutil

    from fastapi.testclient import TestClient

    art = tmp_path / "art"
    shutil.copytree(artefacts / "art", art)
    assert (art / "models" / "models_info.json").is_file()
    path = feature_path(art / "features", 7)
    path.write_bytes(path.read_bytes()[:-100])
    app = create_app(Settings(model_dir=art, threads=1, load_in_background=False))
    with TestClient(app) as c:
        assert c.get("/readyz").status_code == 200
        obj = c.get("/v1/objects/7").json()
        assert obj["cache_status"] == "rebuilt:corrupt" and obj["available"]
        assert obj["symmetries"] is not None


def _copy_art(artefacts, tmp_path):
    import shutil

    art = tmp_path / "art"
    shutil.copytree(artefacts / "art", art)
    return art


def test_a_feature_file_rewritten_for_another_object_is_not_served(artefacts, tmp_path):
    """An entry made consistent for object 5 from object 1's features passes every check the entry
    alone allows; the manifest's sha256 refuses it (rebuilt from the mesh, or unavailable without)."""
    import shutil

    from fastapi.testclient import TestClient

    from dclpose.core.feature_cache import write_features

    art = _copy_art(artefacts, tmp_path)
    five = read_features(feature_path(art / "features", 5))
    forged = replace(
        read_features(feature_path(art / "features", 1)),
        obj_id=5,
        mesh_sha256=five.mesh_sha256,
        diameter_m=five.diameter_m,
        symmetric=five.symmetric,
        continuous=five.continuous,
    )
    write_features(feature_path(art / "features", 5), forged)
    app = create_app(Settings(model_dir=art, threads=1, load_in_background=False))  # art/models: rebuilt
    with TestClient(app) as c:
        obj = c.get("/v1/objects/5").json()
        assert obj["cache_status"] == "rebuilt:hash_mismatch" and obj["available"]
    np.testing.assert_allclose(read_features(feature_path(art / "features", 5)).features, five.features, atol=1e-5)
    write_features(feature_path(art / "features", 5), forged)
    shutil.rmtree(art / "models")  # nothing to rebuild from: unavailable, never served as ok
    app = create_app(Settings(model_dir=art, threads=1, load_in_background=False))
    with TestClient(app) as c:
        obj = c.get("/v1/objects/5").json()
        assert obj["cache_status"] == "hash_mismatch" and not obj["available"]
        assert c.get("/v1/objects/1").json()["cache_status"] == "ok"


def test_a_zeroed_feature_hash_in_the_manifest_is_refused(artefacts, tmp_path):
    import shutil

    from fastapi.testclient import TestClient

    art = _copy_art(artefacts, tmp_path)
    shutil.rmtree(art / "models")
    raw = json.loads((art / "manifest.json").read_text())
    raw["objects"]["7"]["sha256"] = "0" * 64
    (art / "manifest.json").write_text(json.dumps(raw))
    app = create_app(Settings(model_dir=art, threads=1, load_in_background=False))
    with TestClient(app) as c:
        assert c.get("/readyz").status_code == 200
        obj = c.get("/v1/objects/7").json()
        assert obj["cache_status"] == "hash_mismatch" and not obj["available"]


def test_models_info_is_covered_by_the_manifest(artefacts, tmp_path, caplog):
    """A models_info.json edited after the export is not used (logged); a manifest from before the
    hash existed still loads, with a warning."""
    from fastapi.testclient import TestClient

    from dclpose.core.artifacts import sha256_file

    art = _copy_art(artefacts, tmp_path)
    raw = json.loads((art / "manifest.json").read_text())
    assert raw["models_info"] == {
        "file": "models/models_info.json",
        "sha256": sha256_file(art / "models" / "models_info.json"),
    }
    info = json.loads((art / "models" / "models_info.json").read_text())
    info["5"]["diameter"] *= 2  # would otherwise rebuild object 5 at twice its size
    (art / "models" / "models_info.json").write_text(json.dumps(info))
    app = create_app(Settings(model_dir=art, threads=1, load_in_background=False))
    with TestClient(app) as c:
        assert c.get("/readyz").status_code == 200
        obj = c.get("/v1/objects/5").json()
        assert obj["cache_status"] == "ok" and obj["symmetries"] is None  # the models folder was ignored
    assert any("models/models_info.json has sha256" in r.getMessage() for r in caplog.records)

    art2 = _copy_art(artefacts, tmp_path / "old")
    raw = json.loads((art2 / "manifest.json").read_text())
    del raw["models_info"]  # the layout before the key
    (art2 / "manifest.json").write_text(json.dumps(raw))
    caplog.clear()
    app = create_app(Settings(model_dir=art2, threads=1, load_in_background=False))
    with TestClient(app) as c:
        objs = c.get("/v1/objects").json()["objects"]
        assert all(o["cache_status"] == "ok" and o["symmetries"] is not None for o in objs)
    assert any("no models_info hash" in r.getMessage() for r in caplog.records)
