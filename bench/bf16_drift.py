"""How far a bf16 pose graph's rotations drift from fp32 on real crops, per way of mixing.

Usage:
    python bench/bf16_drift.py --artifacts artifacts/demo --data data/demo --split test_masks --n 64

Runs the artefacts' pose graph on `--n` evenly spaced crops of a split (the evaluation's own
preprocessing, PoseDataset) under OpenVINO: fp32, the whole graph in bf16
(INFERENCE_PRECISION_HINT=bf16), and this project's mixed bf16 (dclpose.runtime.openvino_backend:
with and without the bf16 regions between heavy ops); and prints, against onnxruntime fp32 on the
same inputs: how far R leaves SO(3) (max |R R^T - I|), the rotation difference after projecting
onto SO(3) on the asymmetric objects (deg; symmetric ones have no unique rotation), and the
normalised translation difference. Accuracy on whole splits: bench/accuracy_splits.py.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from dclpose.core.cli import parser_from_doc

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv: list[str] | None = None) -> None:
    ap = parser_from_doc("python bench/bf16_drift.py", __doc__)
    ap.add_argument("--artifacts", type=Path, default=ROOT / "artifacts" / "demo")
    ap.add_argument("--data", type=Path, default=ROOT / "data" / "demo")
    ap.add_argument("--split", default="test_masks")
    ap.add_argument("--n", type=int, default=64, help="crops (evenly spaced over the split)")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)

    import openvino as ov

    from dclpose.core.objects import load_object_models
    from dclpose.core.rotations import geodesic_angle_deg, project_to_so3
    from dclpose.model.crops import load_or_build_crops
    from dclpose.model.dataset import PoseDataset
    from dclpose.model.predict import OnnxPosePredictor
    from dclpose.runtime.openvino_backend import compile_properties, mix_bf16
    from dclpose.runtime.sessions import SessionConfig

    ref = OnnxPosePredictor(args.artifacts, "fp32", args.threads)
    m = ref.manifest
    objects = load_object_models(args.data / "models", m.n_model, seed=0)
    ds = PoseDataset(load_or_build_crops(args.data, args.split, min_visib_fract=0.1), objects, m.n_obs, seed=123)
    samples = [ds[int(i)] for i in np.linspace(0, len(ds) - 1, min(args.n, len(ds))).astype(int)]
    ids = [int(s["obj_id"]) for s in samples]
    feeds = {
        "points_obs": np.stack([np.asarray(s["points_obs"]) for s in samples]).astype(np.float32),
        "colors_obs": np.stack([np.asarray(s["colors_obs"]) for s in samples]).astype(np.float32),
        "model_features": np.stack([ref.features[i].features for i in ids]).astype(np.float32),
        "points_model": np.stack([ref.features[i].points_norm for i in ids]).astype(np.float32),
    }
    base = ref.network.pose(**feeds)
    info = json.loads((args.data / "models" / "models_info.json").read_text())
    asym = np.array(
        [not info[str(i)].get("symmetries_discrete") and not info[str(i)].get("symmetries_continuous") for i in ids]
    )

    core = ov.Core()
    props = compile_properties(SessionConfig(args.threads))
    variants = {
        "openvino fp32": (None, "f32"),
        "whole graph bf16 (hint)": (None, "bf16"),
        "mixed, heavy ops only": ((), "f32"),
        "mixed + regions (served)": ("default", "f32"),
    }
    print(f"{args.split}: {len(ids)} crops, {int(asym.sum())} of asymmetric objects; against onnxruntime fp32")
    print(f"{'variant':<26}{'bf16 ops':>9}{'|RRt-I| med':>13}{'max':>8}{'dR med':>8}{'p90':>8}{'dt_norm med':>13}")
    for name, (region, hint) in variants.items():
        model = core.read_model(str(m.path(m.pose_files["fp32"])))
        n = 0 if region is None else (mix_bf16(model) if region == "default" else mix_bf16(model, region=region))
        compiled = core.compile_model(model, "CPU", {**props, "INFERENCE_PRECISION_HINT": hint})
        req = compiled.create_infer_request()
        names = [i.get_any_name() for i in compiled.inputs]
        Rs, ts = [], []
        for b in range(0, len(ids), 8):
            req.infer({k: feeds[k][b : b + 8] for k in names})
            Rs.append(np.array(req.get_tensor("R").data, np.float64))
            ts.append(np.array(req.get_tensor("t_norm").data, np.float64))
        R, t = np.concatenate(Rs), np.concatenate(ts)
        orth = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2))
        dR = geodesic_angle_deg(project_to_so3(R), base["R"])[asym]
        dt = np.linalg.norm(t - base["t_norm"], axis=1)
        print(
            f"{name:<26}{n:>9}{np.median(orth):>13.4f}{orth.max():>8.4f}{np.median(dR):>8.3f}"
            f"{np.percentile(dR, 90):>8.2f}{np.median(dt):>13.4f}"
        )


if __name__ == "__main__":
    main()
