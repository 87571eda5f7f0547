"""Fakes and synthetic frames shared by the service tests (no tests here).

FakeNetwork stands in for the onnxruntime graphs: it returns a fixed pose (identity rotation,
t_norm = 0: the model centred on the observed centroid) and records every batch, so the routes,
the batcher and the pipeline run for real without a model. The synthetic frame is a flat square
patch facing the camera at 0.5 m; the fake objects are flat square patches too, so the fake pose
fits the observation exactly (fit_score 1).
"""

from __future__ import annotations

import base64
import io
import json
import threading
import time

import numpy as np

from dclpose.core.feature_cache import FeatureCache, ObjectFeatures
from dclpose.core.imageio import encode_depth, encode_mask, encode_rgb
from dclpose.core.preprocess import preprocess_crop
from dclpose.runtime.catalog import CatalogEntry, ObjectCatalog
from dclpose.runtime.onboarding import OnboardStore
from dclpose.service.engine import Engine, EngineConfig

N_OBS = N_MODEL = 64
FEATURE_DIM = 4
H, W = 48, 64
FX = FY = 60.0
K = [FX, 0.0, (W - 1) / 2, 0.0, FY, (H - 1) / 2, 0.0, 0.0, 1.0]
Z_MM = 500
PATCH = (slice(19, 29), slice(27, 37))  # 10 x 10 px in the centre


class FakeNetwork:
    model_version = "fake-0001"
    n_obs, n_model, feature_dim = N_OBS, N_MODEL, FEATURE_DIM

    def __init__(self, max_graph_batch=None, fail: Exception | None = None, delay_s: float = 0.0):
        self.max_graph_batch = max_graph_batch
        self.fail = fail
        self.delay_s = delay_s
        self.batches: list[int] = []
        self.gate: threading.Event | None = None

    def encode(self, points_model, colors_model):
        return np.concatenate([points_model, colors_model[..., :1]], axis=-1).astype(np.float32)

    def pose(self, points_obs, colors_obs, model_features, points_model):
        B = len(points_obs)
        assert points_obs.shape == (B, N_OBS, 3) and model_features.shape == (B, N_MODEL, FEATURE_DIM)
        self.batches.append(B)
        if self.gate is not None:
            self.gate.wait(5)
        if self.delay_s:
            time.sleep(self.delay_s)
        if self.fail is not None:
            raise self.fail
        return {
            "R": np.tile(np.eye(3, dtype=np.float32), (B, 1, 1)),
            "t_norm": np.zeros((B, 3), np.float32),
            "conf_obs": np.full((B, N_OBS), 0.5, np.float32),
            "pose_confidence": np.full(B, 0.75, np.float32),
        }


def patch_features(obj_id: int, diameter_m: float = 0.1, symmetric=False, continuous=False) -> ObjectFeatures:
    """A flat 8 x 8 grid of points, +-4 cm, in the object's z = 0 plane."""
    g = np.linspace(-0.04, 0.04, 8)
    xx, yy = np.meshgrid(g, g)
    pts = np.stack([xx.ravel(), yy.ravel(), np.zeros(64)], axis=1).astype(np.float32)
    syms_R = np.eye(3)[None] if not symmetric else np.stack([np.eye(3), np.diag([1.0, -1.0, -1.0])])
    net = FakeNetwork()
    feats = net.encode((pts / diameter_m)[None], np.full((1, 64, 3), 0.5, np.float32))[0]
    return ObjectFeatures(
        obj_id=obj_id,
        points_m=pts,
        colors=np.full((64, 3), 0.5, np.float32),
        features=feats,
        diameter_m=diameter_m,
        syms_R=syms_R,
        syms_t_m=np.zeros((len(syms_R), 3)),
        symmetric=symmetric,
        continuous=continuous,
        mesh_sha256="mesh-" + str(obj_id),
        encoder_sha256="fake-encoder",
        n_points=64,
        seed=0,
    )


def fake_engine(tmp_path, metrics=None, network=None, **config) -> Engine:
    """An Engine with objects 1 (plain), 2 (continuous symmetry), 3 (unavailable) and onboarding in tmp_path."""
    net = network or FakeNetwork()
    entries = [
        CatalogEntry(1, "export", "ok", patch_features(1), 0.1),
        CatalogEntry(2, "export", "rebuilt:stale_encoder", patch_features(2, symmetric=True, continuous=True), 0.1),
        CatalogEntry(3, "export", "corrupt", None, 0.1, detail="checksum mismatch"),
    ]
    store = OnboardStore(
        tmp_path / "onboarded",
        FeatureCache(tmp_path / "onboarded" / "features", "fake-encoder", net.encode, N_MODEL, 0),
    )
    return Engine(net, ObjectCatalog(entries), EngineConfig(**config), metrics, store)


# ----------------------------------------------------------------------------- frames
def frame_arrays():
    """Returns (rgb, depth uint16 mm, mask) of the synthetic frame."""
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[..., 0] = 200
    depth = np.zeros((H, W), np.uint16)
    depth[PATCH] = Z_MM
    mask = np.zeros((H, W), bool)
    mask[PATCH] = True
    return rgb, depth, mask


def expected_t_m(seed: int = 0) -> np.ndarray:
    """The centroid of the sampled observed points: where the fake pose (t_norm = 0) puts the object."""
    rgb, depth, mask = frame_arrays()
    cloud = preprocess_crop(rgb, depth, 1.0, mask, np.reshape(K, (3, 3)), 0.1, N_OBS, seed=seed)
    return cloud.centre_m


def npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def spec(**over) -> dict:
    s = {
        "K": K,
        "depth_unit": "scaled",
        "depth_scale_mm": 1.0,
        "targets": [{"object_id": 1, "mask": "mask_0"}],
        "options": {"t_unit": "mm"},
    }
    s.update(over)
    return s


def multipart(
    request: dict | str | None = None,
    rgb: bytes | None = None,
    depth: bytes | None = None,
    masks: dict[str, bytes] | None = None,
) -> dict:
    """Returns the `files` argument of an httpx multipart request."""
    a_rgb, a_depth, a_mask = frame_arrays()
    req = spec() if request is None else request
    files = {
        "request": (None, req if isinstance(req, str) else json.dumps(req), "application/json"),
        "rgb": ("rgb.png", encode_rgb(a_rgb) if rgb is None else rgb, "image/png"),
        "depth": ("depth.png", encode_depth(a_depth) if depth is None else depth, "image/png"),
    }
    for name, data in ({"mask_0": encode_mask(a_mask)} if masks is None else masks).items():
        files[name] = (f"{name}.png", data, "image/png")
    return files


def json_body(**over) -> dict:
    a_rgb, a_depth, a_mask = frame_arrays()
    body = {
        **spec(),
        "rgb": base64.b64encode(encode_rgb(a_rgb)).decode(),
        "depth": base64.b64encode(encode_depth(a_depth)).decode(),
        "masks": {"mask_0": base64.b64encode(encode_mask(a_mask)).decode()},
    }
    body.update(over)
    return body


def box_ply_bytes(size_mm: float = 80.0) -> bytes:
    """A closed box mesh in millimetres as binary PLY bytes."""
    import tempfile
    from pathlib import Path

    from mesh_fixtures import box_mesh_mm

    from dclpose.core.ply import write_ply

    v, f = box_mesh_mm(size_mm, size_mm, size_mm, np.float64)
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "box.ply"
        write_ply(p, v, f, colors=np.full((8, 3), 180, np.uint8))
        return p.read_bytes()


def box_obj_text(size_m: float = 0.06) -> str:
    h = size_m / 2
    v = [(x, y, z) for x in (-h, h) for y in (-h, h) for z in (-h, h)]
    faces = [(1, 2, 4, 3), (5, 7, 8, 6), (1, 5, 6, 2), (3, 4, 8, 7), (1, 3, 7, 5), (2, 6, 8, 4)]
    return "\n".join([f"v {x} {y} {z}" for x, y, z in v] + [f"f {a} {b} {c} {d}" for a, b, c, d in faces]) + "\n"
