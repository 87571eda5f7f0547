"""Latency of the pose graph per backend x precision x batch: torch eager, onnxruntime fp32 / int8,
OpenVINO fp32 / int8 / mixed bf16 (the service's bf16) / whole-graph bf16 (for reference).

Usage:
    python bench/export_latency.py --artifacts artifacts/demo --threads 2
    python bench/export_latency.py --artifacts artifacts/demo --checkpoint runs/demo/best.pt \\
        --batches 1 8 --reps 30 --int8 full largest --json bench/latency_demo.json
    python bench/export_latency.py --quick      # tiny random model, a few reps: checks the script

Every row runs the pose graph alone on one object's cached features (what a request costs after
onboarding), at each batch size, with ``--threads`` intra-op threads for torch and onnxruntime.
FLOPs per sample are counted from the ONNX graph's MatMul / Gemm / Conv shapes
(``dclpose.export.flops``); "% fp32 pk" divides the achieved rate by an fp32 MatMul peak measured in
the same run (a 1024 x 1024 x 1024 MatMul at the same thread count, the faster of onnxruntime and
OpenVINO), "% bf16 pk" by the bf16 one (the same MatMul in OpenVINO's mixed bf16, on the AMX tiles
where the CPU has them). int8 graphs are quantised into a temporary folder (synthetic calibration on
the cached objects) unless shipped. OpenVINO rows need the ``openvino`` extra (``--no-openvino``
skips them).
Run it on an otherwise idle machine: the numbers are only comparable within one run.
"""

from __future__ import annotations

import json
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from dclpose.core.cli import parser_from_doc

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _time(fn, reps: int, warmup: int) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def _save_matmul_onnx(path: Path, n: int) -> None:
    """Writes a one-node graph, y = a @ b with a, b (n, n) float32, to `path`."""
    import onnx
    from onnx import TensorProto, helper

    graph = helper.make_graph(
        [helper.make_node("MatMul", ["a", "b"], ["y"])],
        "peak",
        [
            helper.make_tensor_value_info("a", TensorProto.FLOAT, [n, n]),
            helper.make_tensor_value_info("b", TensorProto.FLOAT, [n, n]),
        ],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [n, n])],
    )
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]), str(path))


def matmul_peak_gflops(threads: int, n: int = 1024, reps: int = 10) -> float:
    """Returns the fp32 GFLOP/s of one n x n x n onnxruntime MatMul at this thread count."""
    from dclpose.export.runtime import ort_session

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "mm.onnx"
        _save_matmul_onnx(path, n)
        sess = ort_session(path, threads)
        a, b = np.random.rand(n, n).astype(np.float32), np.random.rand(n, n).astype(np.float32)
        times = _time(lambda: sess.run(None, {"a": a, "b": b}), reps, 3)
    return 2.0 * n**3 / min(times) / 1e9


def openvino_peaks_gflops(threads: int, n: int = 1024, reps: int = 10) -> dict[str, float]:
    """Returns the fp32 and (mixed) bf16 GFLOP/s of one n x n x n MatMul on OpenVINO's CPU plugin."""
    from dclpose.runtime.sessions import SessionConfig, cpu_has_native_bf16, open_graph

    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "mm.onnx"
        _save_matmul_onnx(path, n)
        a, b = np.random.rand(n, n).astype(np.float32), np.random.rand(n, n).astype(np.float32)
        for precision in ("fp32", "bf16") if cpu_has_native_bf16() else ("fp32",):
            g = open_graph(path, SessionConfig(threads, backend="openvino", precision=precision))
            times = _time(lambda g=g: g.run(["y"], {"a": a, "b": b}), reps, 3)
            out[precision] = 2.0 * n**3 / min(times) / 1e9
    return out


def _openvino_bf16_hint_graph(path: Path, threads: int):
    """The pose graph under OpenVINO's own whole-graph bf16 (INFERENCE_PRECISION_HINT=bf16): the
    reference the service's mixed bf16 is measured against (not served: its rotations drift)."""
    import openvino as ov

    from dclpose.runtime.openvino_backend import compile_properties
    from dclpose.runtime.sessions import SessionConfig

    props = {**compile_properties(SessionConfig(threads)), "INFERENCE_PRECISION_HINT": "bf16"}
    compiled = ov.Core().compile_model(str(path), "CPU", props)
    req = compiled.create_infer_request()
    names = [i.get_any_name() for i in compiled.inputs]
    return lambda x: req.infer({k: x[k] for k in names})


def _quick_artifacts(tmp: Path) -> tuple[Path, Path]:
    """Exports a random-init tiny model on two box objects; returns (artefact folder, checkpoint)."""
    import torch

    sys.path.insert(0, str(ROOT / "tests"))
    from test_export import tiny_checkpoint  # noqa: E402  (test helpers: boxes and a tiny checkpoint)
    from test_feature_cache import write_models  # noqa: E402

    from dclpose.export.pipeline import export_artifacts

    torch.set_num_threads(1)
    ckpt = tiny_checkpoint(tmp / "tiny.pt")
    art = tmp / "art"
    export_artifacts(ckpt, write_models(tmp / "models"), art, parity_batches=(1,))
    return art, ckpt


def main(argv: list[str] | None = None) -> None:
    ap = parser_from_doc("python bench/export_latency.py", __doc__)
    ap.add_argument("--artifacts", type=Path, help="artefact folder written by python -m dclpose.export.cli")
    ap.add_argument(
        "--checkpoint",
        type=Path,
        help="checkpoint for the torch eager row (default: the manifest's extra.checkpoint.path)",
    )
    ap.add_argument("--threads", type=int, default=2, help="intra-op threads for torch and onnxruntime (default 2)")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8], help="batch sizes (default 1 8)")
    ap.add_argument("--reps", type=int, default=20, help="timed runs per row (default 20)")
    ap.add_argument("--warmup", type=int, default=3, help="untimed runs per row (default 3)")
    ap.add_argument(
        "--int8",
        nargs="*",
        default=["full", "largest"],
        choices=("full", "largest"),
        help="int8 variants to quantise and time (default: full largest; none: --int8)",
    )
    ap.add_argument("--coverage", type=float, default=0.8, help="FLOP coverage of --int8 largest (default 0.8)")
    ap.add_argument("--calib-samples", type=int, default=32, help="synthetic calibration samples (default 32)")
    ap.add_argument("--torch-bf16", action="store_true", help="add a torch eager row under bf16 autocast")
    ap.add_argument("--no-torch", action="store_true", help="skip the torch eager rows")
    ap.add_argument("--no-openvino", action="store_true", help="skip the OpenVINO rows")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows as JSON here")
    ap.add_argument(
        "--quick",
        action="store_true",
        help="export a tiny random model into a temp folder and time it with 1 thread, 3 reps",
    )
    args = ap.parse_args(argv)

    import torch

    from dclpose.core.artifacts import read_manifest, verify_files
    from dclpose.core.feature_cache import read_features
    from dclpose.export.flops import graph_flops
    from dclpose.export.quantize import quantize_pose, synthetic_calibration
    from dclpose.export.runtime import ort_session, run_pose
    from dclpose.model.checkpoint import load_model_checkpoint
    from dclpose.runtime.network import POSE_OUTPUTS
    from dclpose.runtime.sessions import SessionConfig, cpu_has_native_bf16, open_graph, openvino_installed

    tmp_ctx = tempfile.TemporaryDirectory()
    tmp = Path(tmp_ctx.name)
    if args.quick:
        args.threads, args.reps, args.warmup = 1, 3, 1
        args.artifacts, args.checkpoint = _quick_artifacts(tmp)
    if args.artifacts is None:
        ap.error("--artifacts is required (or --quick)")
    torch.set_num_threads(args.threads)
    m = read_manifest(args.artifacts)
    verify_files(m)
    entry = read_features(m.path(next(iter(m.objects.values()))["file"]))

    graphs = {"ort fp32": m.path(m.pose_files["fp32"])}
    if "int8" in m.pose_files:
        graphs["ort int8 (shipped)"] = m.path(m.pose_files["int8"])
    if args.int8:
        entries = [read_features(m.path(e["file"])) for e in m.objects.values()]
        calib = synthetic_calibration(entries, m.n_obs, args.calib_samples)
        for mode in args.int8:
            out = tmp / f"pose_int8_{mode}.onnx"
            info = quantize_pose(graphs["ort fp32"], out, calib, mode=mode, coverage=args.coverage)
            graphs[f"ort int8 {mode}"] = out
            print(
                f"int8 {mode}: {info.nodes_quantized} MatMul/Gemm/Conv nodes "
                f"({100 * info.flops_fraction:.0f} % of their FLOPs), {info.bytes_int8 / 1e6:.1f} MB"
            )

    net = None
    if not args.no_torch:
        ckpt = args.checkpoint or Path(m.extra.get("checkpoint", {}).get("path", ""))
        if ckpt and Path(ckpt).is_file():
            net, _, _ = load_model_checkpoint(Path(ckpt))
        else:
            print(f"no checkpoint at {ckpt!s}: skipping the torch rows (pass --checkpoint)")

    use_ov = openvino_installed() and not args.no_openvino
    ov_graphs: dict[str, tuple[Path, str]] = {}
    if use_ov:
        ov_graphs["openvino fp32"] = (graphs["ort fp32"], "fp32")
        if "int8" in m.pose_files:
            ov_graphs["openvino int8 (shipped)"] = (m.path(m.pose_files["int8"]), "fp32")
        if cpu_has_native_bf16():
            ov_graphs["openvino bf16 (mixed)"] = (graphs["ort fp32"], "bf16")
    peak = matmul_peak_gflops(args.threads)
    ov_peaks = openvino_peaks_gflops(args.threads) if use_ov else {}
    peak = max(peak, ov_peaks.get("fp32", 0.0))
    peak_bf16 = ov_peaks.get("bf16", float("nan"))
    flops = graph_flops(graphs["ort fp32"], batch=1)
    from dclpose.runtime.sessions import cpu_summary

    print(cpu_summary())
    print(
        f"threads {args.threads}; MatMul peaks fp32 {peak:.0f}, bf16 {peak_bf16:.0f} GFLOP/s; pose graph "
        f"{flops / 1e9:.3f} GFLOP/sample (MatMul/Gemm/Conv); N_X={m.n_obs}, N_Y={m.n_model}, {m.model_version}"
    )

    rows = []
    for batch in args.batches:
        rng = np.random.default_rng(batch)
        x = {
            "points_obs": (rng.random((batch, m.n_obs, 3)) - 0.5).astype(np.float32),
            "colors_obs": rng.random((batch, m.n_obs, 3)).astype(np.float32),
            "model_features": np.repeat(entry.features[None], batch, 0),
            "points_model": np.repeat(entry.points_norm[None], batch, 0),
        }
        runners = {}
        if net is not None:
            tx = {k: torch.from_numpy(v) for k, v in x.items()}

            def eager(bf16=False, tx=tx):
                with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                    net.forward_with_model_features(
                        tx["points_obs"], tx["colors_obs"], tx["model_features"], tx["points_model"]
                    )

            runners["torch eager fp32"] = eager
            if args.torch_bf16:
                runners["torch eager bf16"] = lambda: eager(True)
        for name, path in graphs.items():
            sess = ort_session(path, args.threads)
            runners[name] = lambda sess=sess, x=x: run_pose(sess, x)
        for name, (path, precision) in ov_graphs.items():
            g = open_graph(path, SessionConfig(args.threads, backend="openvino", precision=precision))
            feeds = {k: x[k] for k in g.input_names}
            runners[name] = lambda g=g, feeds=feeds: g.run(POSE_OUTPUTS, feeds)
        if use_ov and cpu_has_native_bf16():
            hint = _openvino_bf16_hint_graph(graphs["ort fp32"], args.threads)
            runners["openvino bf16 (whole graph)"] = lambda hint=hint, x=x: hint(x)
        for name, fn in runners.items():
            t = _time(fn, args.reps, args.warmup)
            med = statistics.median(t)
            p90 = float(np.percentile(t, 90))
            rate = flops * batch / med / 1e9
            rows.append(
                {
                    "variant": name,
                    "batch": batch,
                    "threads": args.threads,
                    "median_ms": 1000 * med,
                    "p90_ms": 1000 * p90,
                    "ms_per_sample": 1000 * med / batch,
                    "samples_per_s": batch / med,
                    "gflop_per_sample": flops / 1e9,
                    "gflops": rate,
                    "peak_fraction": rate / peak,
                    "bf16_peak_fraction": rate / peak_bf16,
                }
            )

    head = (
        f"{'variant':<28}{'batch':>6}{'median ms':>11}{'p90 ms':>9}"
        f"{'ms/sample':>11}{'samples/s':>11}{'GFLOP/s':>9}{'% fp32 pk':>10}{'% bf16 pk':>10}"
    )
    print(head)
    for r in rows:
        print(
            f"{r['variant']:<28}{r['batch']:>6}{r['median_ms']:>11.2f}{r['p90_ms']:>9.2f}{r['ms_per_sample']:>11.2f}"
            f"{r['samples_per_s']:>11.1f}{r['gflops']:>9.1f}{100 * r['peak_fraction']:>9.0f}%"
            + (f"{100 * r['bf16_peak_fraction']:>9.0f}%" if not math.isnan(r["bf16_peak_fraction"]) else f"{'-':>10}")
        )
    if args.json:
        args.json.write_text(
            json.dumps(
                {
                    "peak_gflops": peak,
                    "bf16_peak_gflops": peak_bf16,
                    "gflop_per_sample": flops / 1e9,
                    "model_version": m.model_version,
                    "rows": rows,
                },
                indent=2,
            )
        )
    tmp_ctx.cleanup()


if __name__ == "__main__":
    main()
