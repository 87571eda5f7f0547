"""Side-by-side latency of the fp32 pose graphs of several artefact folders, interleaved call by call.

Usage:
    python bench/graph_ab.py artifacts/demo runs/art_k1 runs/art_k0 --threads 2 --reps 200
    python bench/graph_ab.py artifacts/demo runs/other --batches 1 8 --json runs/graph_ab.json

Every folder's pose graph gets one onnxruntime session and the same inputs (one object's cached
features, random observed points, as ``bench/export_latency.py``); each timed round calls every
graph once, in an order that rotates per round, so drift and neighbours on a shared machine hit all
graphs alike. "ratio" is the median over rounds of (this graph's time / the first graph's time in
the same round): the figure to quote on a noisy machine. Prints a markdown table.
"""

from __future__ import annotations

import json
import statistics
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from dclpose.core.cli import parser_from_doc


def main(argv: list[str] | None = None) -> None:
    ap = parser_from_doc("python bench/graph_ab.py", __doc__)
    ap.add_argument("artifacts", type=Path, nargs="+", help="artefact folders (the first is the reference)")
    ap.add_argument("--threads", type=int, default=2, help="intra-op threads per session (default 2)")
    ap.add_argument("--batches", type=int, nargs="+", default=[1], help="batch sizes (default 1)")
    ap.add_argument("--reps", type=int, default=200, help="timed rounds per batch size (default 200)")
    ap.add_argument("--warmup", type=int, default=5, help="untimed rounds per batch size (default 5)")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows as JSON here")
    args = ap.parse_args(argv)
    if args.reps < 1 or args.warmup < 0 or min(args.batches) < 1:
        ap.error("--reps and --batches must be >= 1, --warmup >= 0")

    from dclpose.core.artifacts import read_manifest, verify_files
    from dclpose.core.feature_cache import read_features
    from dclpose.export.flops import graph_flops
    from dclpose.export.runtime import ort_session, run_pose
    from dclpose.runtime.sessions import cpu_summary

    graphs = []
    for folder in args.artifacts:
        m = read_manifest(folder)
        verify_files(m)
        entry = read_features(m.path(next(iter(m.objects.values()))["file"]))
        path = m.path(m.pose_files["fp32"])
        graphs.append((str(folder), m, entry, ort_session(path, args.threads), graph_flops(path, batch=1)))
    n_obs = {g[1].n_obs for g in graphs}
    if len(n_obs) != 1:
        ap.error(f"the folders' graphs take different numbers of observed points: {sorted(n_obs)}")

    started = datetime.now(timezone.utc)
    with open("/proc/loadavg") as f:
        load_before = f.read().split()[0]
    rows = []
    for batch in args.batches:
        rng = np.random.default_rng(batch)
        pts = (rng.random((batch, graphs[0][1].n_obs, 3)) - 0.5).astype(np.float32)
        cols = rng.random((batch, graphs[0][1].n_obs, 3)).astype(np.float32)
        feeds = [
            {
                "points_obs": pts,
                "colors_obs": cols,
                "model_features": np.repeat(e.features[None], batch, 0),
                "points_model": np.repeat(e.points_norm[None], batch, 0),
            }
            for _, _, e, _, _ in graphs
        ]
        times = [[] for _ in graphs]
        for r in range(args.warmup + args.reps):
            order = [(r + i) % len(graphs) for i in range(len(graphs))]
            for i in order:
                t0 = time.perf_counter()
                run_pose(graphs[i][3], feeds[i])
                dt = time.perf_counter() - t0
                if r >= args.warmup:
                    times[i].append(dt)
        ref = np.asarray(times[0])
        for (name, m, _, _, flops), t in zip(graphs, times):
            med = statistics.median(t)
            rows.append(
                {
                    "artifacts": name,
                    "model_version": m.model_version,
                    "refine_iters": m.extra.get("refine_iters", "-"),
                    "batch": batch,
                    "gflop_per_sample": flops / 1e9,
                    "median_ms": 1000 * med,
                    "p90_ms": 1000 * float(np.percentile(t, 90)),
                    "ms_per_sample": 1000 * med / batch,
                    "gflops": flops * batch / med / 1e9,
                    "ratio": float(np.median(np.asarray(t) / ref)),
                }
            )
    with open("/proc/loadavg") as f:
        load_after = f.read().split()[0]
    print(
        f"{cpu_summary()}; {args.threads} threads; {args.reps} interleaved rounds; "
        f"{started:%Y-%m-%d %H:%M} UTC, {(datetime.now(timezone.utc) - started).total_seconds():.0f} s; "
        f"load average {load_before} before, {load_after} after"
    )
    print(
        "\n| artefacts | model version | refine iters | batch | GFLOP / sample | median ms | p90 ms "
        "| ms / sample | GFLOP/s | ratio to first |\n|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"
    )
    for r in rows:
        print(
            f"| {r['artifacts']} | {r['model_version']} | {r['refine_iters']} "
            f"| {r['batch']} | {r['gflop_per_sample']:.3f} | {r['median_ms']:.2f} | {r['p90_ms']:.2f} "
            f"| {r['ms_per_sample']:.2f} | {r['gflops']:.1f} | {r['ratio']:.3f} |"
        )
    if args.json:
        args.json.write_text(json.dumps({"started": started.isoformat(), "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
