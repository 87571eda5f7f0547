"""Grid-resolution sweep: latency against accuracy of the dense-voxel backbone at G^3 voxels.

Usage:
    python bench/grid_sweep.py --data data/demo --init checkpoints/demo/model.pt --grids 16 24 32 \\
        --steps 200 --batch-size 8 --out runs/grid_sweep

For each grid G: fine-tune the demo weights at G (``python -m dclpose.model.train --init CKPT --set grid=G
--max-steps STEPS``; the voxel convolutions' weights do not depend on G, only the voxel size
does, so each grid starts from the same weights and gets the same extra budget; G = 16 is the
same fine-tune at the trained grid, the fair reference), evaluate it on the test split, export
it to ONNX (parity checked) and time the exported pose graph with onnxruntime at batch 1 and 8
with --threads threads, plus its FLOPs. The timing runs after all training, one grid after
another in this process, so the rows compare side by side. Resumable per grid (finished runs,
evaluations and exports are reused). Prints a markdown table and writes it to OUT/table.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from datetime import date
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def run(cmd: list[str]) -> None:
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT)


def step_of(ckpt: Path) -> int:
    import torch

    return int(torch.load(ckpt, map_location="cpu", weights_only=False)["schedule"]["step"])


def time_pose_graph(art: Path, threads: int, batch: int, reps: int) -> float:
    """Median ms of one pose-graph call at `batch` on the artefacts' own cached features."""
    from dclpose.core.artifacts import read_manifest
    from dclpose.core.feature_cache import feature_path, read_features
    from dclpose.export.runtime import ort_session, run_pose

    m = read_manifest(art)
    sess = ort_session(m.path(m.pose_files["fp32"]), threads)
    obj = read_features(feature_path(m.path(m.features_dir), sorted(m.objects)[0]))
    rng = np.random.default_rng(0)
    inputs = {
        "points_obs": rng.normal(scale=0.2, size=(batch, m.n_obs, 3)).astype(np.float32),
        "colors_obs": rng.random((batch, m.n_obs, 3), dtype=np.float32),
        "model_features": np.repeat(obj.features[None], batch, 0).astype(np.float32),
        "points_model": np.repeat(obj.points_norm[None], batch, 0).astype(np.float32),
    }
    inputs = {i.name: inputs[i.name] for i in sess.get_inputs()}
    for _ in range(3):
        run_pose(sess, inputs)
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        run_pose(sess, inputs)
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    ap.add_argument("--data", type=Path, required=True, help="BOP dataset root with train and test splits")
    ap.add_argument(
        "--init", type=Path, default=ROOT / "checkpoints" / "demo" / "model.pt", help="weights every grid starts from"
    )
    ap.add_argument("--grids", type=int, nargs="+", default=[16, 24, 32])
    ap.add_argument("--steps", type=int, default=200, help="fine-tuning steps per grid (equal for all)")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--lr", type=float, default=2e-4, help="fine-tuning learning rate")
    ap.add_argument("--train-threads", type=int, default=1)
    ap.add_argument("--eval-samples", type=int, default=None, help="evenly spaced test subset (default: all)")
    ap.add_argument("--threads", type=int, default=2, help="onnxruntime threads of the timing")
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--skip-train", action="store_true", help="only time and tabulate what exists")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "grid_sweep")
    args = ap.parse_args(argv)
    py = sys.executable
    from dclpose.model.evaluate import checkpoint_command
    from dclpose.model.train import fixed_budget_command

    for g in args.grids:
        run_dir = args.out / f"g{g}"
        ckpt = run_dir / "last.pt"
        if not args.skip_train and not (ckpt.exists() and step_of(ckpt) >= args.steps):
            options = ["--preset", "demo", "--init", str(args.init), "--set", f"grid={g}", "--lr", str(args.lr)]
            options += ["--threads", str(args.train_threads)]
            run(fixed_budget_command(args.data, run_dir, args.steps, args.batch_size, *options))
        if ckpt.exists() and not (run_dir / "eval" / "metrics.json").exists():
            options = ["--threads", str(args.train_threads)]
            options += ["--max-samples", str(args.eval_samples)] if args.eval_samples else []
            run(checkpoint_command(ckpt, args.data, "test", run_dir / "eval", *options))
        if ckpt.exists() and not (run_dir / "art" / "manifest.json").exists():
            run(
                [
                    py,
                    "-m",
                    "dclpose.export.cli",
                    "--checkpoint",
                    str(ckpt),
                    "--models",
                    str(args.data / "models"),
                    "--out",
                    str(run_dir / "art"),
                    "--overwrite",
                    "--parity-batches",
                    "1",
                    "--name",
                    f"grid{g}",
                    "-q",
                ]
            )

    from dclpose.core.artifacts import read_manifest
    from dclpose.export.flops import graph_flops

    rows = []
    for g in args.grids:
        run_dir = args.out / f"g{g}"
        art = run_dir / "art"
        if not (art / "manifest.json").exists():
            rows.append(f"| {g}^3 | not run | | | | | |")
            continue
        m = read_manifest(art)
        gflop = graph_flops(m.path(m.pose_files["fp32"]), 1) / 1e9
        b1 = time_pose_graph(art, args.threads, 1, args.reps)
        b8 = time_pose_graph(art, args.threads, 8, max(5, args.reps // 4)) / 8
        s = json.loads((run_dir / "eval" / "metrics.json").read_text())
        mean = s["mean"]
        rows.append(
            f"| {g}^3 | {gflop:.2f} | {b1:.2f} | {b8:.2f} | {s['n_targets']} | {mean['adds_auc']:.2f} | "
            f"{mean['add_s_lt_0_1d']:.2f} |"
        )
        print(rows[-1], flush=True)
    table = (
        "\n".join(
            [
                f"Grid sweep, {date.today()}, {platform.node()} ({len(os.sched_getaffinity(0))} CPUs): "
                f"each grid fine-tuned from `{args.init}` for {args.steps} steps x batch {args.batch_size} "
                f"(lr {args.lr}, bf16), onnxruntime fp32 with {args.threads} threads, median of {args.reps} calls.",
                "",
                "| grid | GFLOP / sample | pose graph b1 (ms) | b8 per sample (ms) | test targets | ADD-S AUC (%) "
                "| ADD(-S) < 0.1 d (%) |",
                "|---|---:|---:|---:|---:|---:|---:|",
                *rows,
            ]
        )
        + "\n"
    )
    print(table)
    (args.out / "table.md").write_text(table)


if __name__ == "__main__":
    main()
