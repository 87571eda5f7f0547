"""The serving path (dclpose.core, .runtime, .api, .service, .clients) must import with torch made unimportable, and the
service must serve with OpenCV and scipy unimportable too (the image has neither)."""

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SERVING_PACKAGES = ("dclpose.core", "dclpose.runtime", "dclpose.api", "dclpose.service", "dclpose.clients")
FORBIDDEN = ("torch", "pybullet", "trimesh", "onnx")  # onnx (not onnxruntime) is export-only

SCRIPT = textwrap.dedent(
    """
    import importlib, pkgutil, sys
    from importlib.abc import MetaPathFinder

    FORBIDDEN = {forbidden!r}

    class Block(MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in FORBIDDEN:
                raise ImportError(f"{{name}} is not allowed on the serving path")
            return None

    sys.meta_path.insert(0, Block())
    imported = []
    for pkg_name in {packages!r}:
        try:
            pkg = importlib.import_module(pkg_name)
        except ModuleNotFoundError as err:
            if err.name == pkg_name:
                continue  # a package that does not exist yet
            raise
        imported.append(pkg_name)
        for mod in pkgutil.walk_packages(pkg.__path__, pkg_name + "."):
            importlib.import_module(mod.name)
            imported.append(mod.name)
    leaked = sorted(m for m in sys.modules if m.split(".")[0] in FORBIDDEN)
    assert not leaked, leaked
    print("\\n".join(imported))
    """
)


def test_serving_path_imports_without_torch():
    code = SCRIPT.format(forbidden=FORBIDDEN, packages=SERVING_PACKAGES)
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    imported = out.stdout.split()
    for module in (
        "dclpose.core.camera",
        "dclpose.core.preprocess",
        "dclpose.core.rotations",
        "dclpose.core.metrics",
        "dclpose.core.bop.scene",
        "dclpose.core.bop.models",
        "dclpose.core.bop.results",
        "dclpose.core.icp",
    ):
        assert module in imported


def test_the_blocker_really_blocks():
    # the same script with a serving module that imports torch must fail
    code = SCRIPT.format(forbidden=FORBIDDEN, packages=("dclpose.synth",))
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode != 0 and "not allowed on the serving path" in out.stderr


# The service image installs only the base dependencies: no OpenCV, no scipy (pyproject's `cv`
# extra). With those blocked as well, every serving module must import, the bundled demo model
# must load (onnxruntime), answer a pose request and onboard a mesh (its diameter without scipy),
# and the typed errors must stay the same. Only the modules listed here may need the extra.
NOT_SERVED = FORBIDDEN + ("cv2", "scipy")
NEEDS_CV_EXTRA = {"dclpose.core.draw", "dclpose.clients.overlays"}  # pose overlays drawn with OpenCV

SERVE_SCRIPT = textwrap.dedent(
    """
    import importlib, json, pkgutil, sys, tempfile, time
    from importlib.abc import MetaPathFinder
    from pathlib import Path

    BLOCKED = {blocked!r}

    class Block(MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in BLOCKED:
                raise ImportError(f"{{name}} is not installed in the service image")
            return None

    sys.meta_path.insert(0, Block())
    root = Path({root!r})
    sys.path.insert(0, str(root / "tests"))
    failed = {{}}
    for pkg_name in {packages!r}:
        pkg = importlib.import_module(pkg_name)
        for mod in pkgutil.walk_packages(pkg.__path__, pkg_name + "."):
            try:
                importlib.import_module(mod.name)
            except ImportError as e:
                failed[mod.name] = str(e)

    from fastapi.testclient import TestClient

    from dclpose.core import imageio
    from dclpose.service.main import create_app
    from dclpose.service.settings import Settings
    from test_service_support import box_ply_bytes, frame_arrays, json_body, multipart, spec

    out = {{"failed": failed, "codecs": imageio.available_codecs()}}
    with tempfile.TemporaryDirectory() as tmp:
        settings = Settings(model_dir=root / "artifacts" / "demo", onboard_dir=Path(tmp) / "onboarded", threads=1)
        with TestClient(create_app(settings)) as c:
            t0 = time.time()
            while c.get("/readyz").status_code != 200:
                assert time.time() - t0 < 240, c.get("/readyz").text
                time.sleep(0.2)
            r = c.post("/v1/pose", files=multipart())
            out["pose"] = [r.status_code, r.json()]
            net = c.app.state.engine.network
            out["backend"] = [net.backend, net.precision]
            r = c.post("/v1/pose", json=json_body())
            out["pose_json"] = r.status_code
            r = c.post("/v1/objects", files={{"mesh": ("box.ply", box_ply_bytes(80.0))}}, data={{"mesh_unit": "mm"}})
            out["onboard"] = [r.status_code, r.json()]
            new_id = r.json().get("object_id")
            r = c.post("/v1/pose", files=multipart(spec(targets=[{{"object_id": new_id, "mask": "mask_0"}}])))
            out["pose_onboarded"] = r.status_code
            _, depth, mask = frame_arrays()
            errors = {{"corrupt": multipart(rgb=b"not an image"),
                      "eight_bit_depth": multipart(depth=imageio.encode_mask(depth > 0)),
                      "sixteen_bit_rgb": multipart(rgb=imageio.encode_depth(depth))}}
            out["errors"] = {{}}
            for k, files in errors.items():
                r = c.post("/v1/pose", files=files)
                out["errors"][k] = [r.status_code, r.json().get("code")]
    out["leaked"] = sorted({{m.split(".")[0] for m in sys.modules if m.split(".")[0] in BLOCKED}})
    print(json.dumps(out))
    """
)


def _openvino_installed() -> bool:
    from dclpose.runtime.sessions import openvino_installed

    return openvino_installed()


@pytest.mark.parametrize(
    "image",
    [
        pytest.param(False, id="pip-install"),  # the base install: onnxruntime, no openvino
        # the container: openvino instead of onnxruntime (Dockerfile), both graphs on openvino
        pytest.param(
            True,
            id="image-openvino-only",
            marks=pytest.mark.skipif(not _openvino_installed(), reason="the openvino extra is not installed"),
        ),
    ],
)
def test_service_serves_without_opencv_and_scipy(image):
    blocked = NOT_SERVED + (("onnxruntime",) if image else ("openvino",))
    code = SERVE_SCRIPT.format(blocked=blocked, root=str(ROOT), packages=SERVING_PACKAGES)
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-4000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert set(res["failed"]) == NEEDS_CV_EXTRA, res["failed"]
    assert all("cv2" in why for why in res["failed"].values()), res["failed"]
    assert res["codecs"] == ["pillow"] and res["leaked"] == []
    assert res["backend"] == (["openvino", res["backend"][1]] if image else ["onnxruntime", "fp32"]), res["backend"]
    status, body = res["pose"]
    assert status == 200, body
    pose = body["results"][0]
    assert [len(row) for row in pose["R"]] == [3, 3, 3] and len(pose["t"]) == 3 and pose["object_id"] == 1
    assert pose["refinement"]["icp"]["source"] == "mesh"  # the demo folder's meshes, without scipy
    assert res["pose_json"] == 200
    status, body = res["onboard"]
    assert status == 201, body
    assert abs(body["diameter_mm"] - 80 * 3**0.5) < 1e-3
    assert res["pose_onboarded"] == 200
    assert res["errors"] == {
        "corrupt": [422, "corrupt_image"],
        "eight_bit_depth": [422, "bad_depth_dtype"],
        "sixteen_bit_rgb": [422, "bad_dtype"],
    }
