"""End to end with the shipped demo model: freshly rendered frames (scenes the model never saw)
posted over HTTP to a real uvicorn on 127.0.0.1 serving artifacts/demo; the answers are checked
against the ground truth of the render.

Measured with this render (seed 23, 18 targets; the test prints it), demo model v2 with the
service's default ICP (2026-12-15): 16 of 18 within 1 cm and 5 degrees, median 0.0 degrees and
0.0 mm (noise-free depth: ICP lands on the surface), worst 31.3 degrees / 25.8 mm (a target the
network put in the wrong basin, which ICP refuses to move). The first demo model without ICP
gave 7 of 18, median 5.9 degrees and 3.9 mm. The bounds guard the new level with a margin:
median translation < 5 mm, median rotation < 3 degrees, at least two thirds of the targets
within 1 cm and 5 degrees, every translation < 3 cm.
"""

import json
from dataclasses import replace
from pathlib import Path

import httpx
import numpy as np
import pytest
from clients_support import ThreadServer, wait_ready

from dclpose.core.bop.scene import BopScene
from dclpose.core.imageio import encode_depth, encode_mask, encode_rgb
from dclpose.service.main import create_app
from dclpose.service.settings import Settings
from dclpose.synth.cli import generate
from dclpose.synth.scenes import SceneConfig

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "artifacts" / "demo"
# Uncluttered frames of the demo's asymmetric objects (duck, teddy, mug, bunny), so the rotation
# error needs no symmetry handling; 0.45-0.55 m as a tabletop robot camera.
SCENE = replace(
    SceneConfig(), frames_per_scene=2, objects_per_scene=(3, 3), distractors_per_scene=(0, 0), distance_m=(0.45, 0.55)
)
OBJ_IDS = [1, 2, 3, 6]
MIN_PX = 400


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    root = tmp_path_factory.mktemp("demo_e2e")
    generate(root, "test", 3, SCENE, seed=23, workers=1, progress=False, obj_ids=OBJ_IDS)
    return root


@pytest.fixture(scope="module")
def demo_url(tmp_path_factory):
    settings = Settings(model_dir=DEMO, onboard_dir=tmp_path_factory.mktemp("onboarded"), threads=1, log_format="text")
    with ThreadServer(create_app(settings)) as srv:
        wait_ready(srv.url, timeout_s=30)
        yield srv.url


def frame_files(scene: BopScene, im: int):
    cam = scene.camera(im)
    targets, files, gts = [], {}, []
    for k, gt in enumerate(scene.gt(im)):
        m = scene.mask_visib(im, k)
        if m.sum() < MIN_PX:
            continue
        name = f"mask_{k}"
        targets.append({"object_id": gt.obj_id, "mask": name})
        files[name] = (f"{name}.png", encode_mask(m), "image/png")
        gts.append(gt)
    request = {
        "K": cam.K.reshape(-1).tolist(),
        "depth_unit": "scaled",
        "depth_scale_mm": cam.depth_scale_mm,
        "targets": targets,
        "options": {"t_unit": "mm"},
    }
    files.update(
        {
            "request": (None, json.dumps(request), "application/json"),
            "rgb": ("rgb.png", encode_rgb(scene.rgb(im)), "image/png"),
            "depth": ("depth.png", encode_depth(scene.depth_raw(im)), "image/png"),
        }
    )
    return files, gts


def test_demo_model_answers_rendered_frames_within_1cm_and_5deg(rendered, demo_url):
    rot_deg, trans_mm = [], []
    with httpx.Client(base_url=demo_url, timeout=60) as c:
        for scene_dir in sorted((rendered / "test").iterdir()):
            if not scene_dir.is_dir():
                continue
            scene = BopScene(scene_dir)
            for im in scene.im_ids():
                files, gts = frame_files(scene, im)
                r = c.post("/v1/pose", files=files)
                assert r.status_code == 200, r.text
                body = r.json()
                assert body["model_version"].startswith("dclnet-demo-") and len(body["results"]) == len(gts)
                for res, gt in zip(body["results"], gts):
                    assert res["object_id"] == gt.obj_id and res["t_unit"] == "mm"
                    R = np.asarray(res["R"], float)
                    cos = np.clip((np.trace(gt.R.T @ R) - 1) / 2, -1, 1)
                    rot_deg.append(float(np.degrees(np.arccos(cos))))
                    trans_mm.append(float(np.linalg.norm(np.asarray(res["t"], float) - gt.t_m * 1000)))
    rot_deg, trans_mm = np.array(rot_deg), np.array(trans_mm)
    ok = (rot_deg < 5) & (trans_mm < 10)
    summary = (
        f"{ok.sum()}/{ok.size} within 1 cm and 5 deg; median {np.median(rot_deg):.1f} deg, "
        f"{np.median(trans_mm):.1f} mm; worst {rot_deg.max():.1f} deg, {trans_mm.max():.1f} mm"
    )
    print(summary)
    assert ok.size >= 12, "the render should give at least a dozen targets"
    assert np.median(trans_mm) < 5 and np.median(rot_deg) < 3, summary
    assert ok.mean() >= 2 / 3, summary
    assert trans_mm.max() < 30, summary
