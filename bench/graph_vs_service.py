"""End to end against the pose graph alone, interleaved: issue 14's ratio on a host whose speed drifts.

Usage:
    python bench/graph_vs_service.py                                   # starts a service on 127.0.0.1
    python bench/graph_vs_service.py --rounds 12 --per-round 10 --json runs/graph_vs_service.json
    python bench/graph_vs_service.py --url http://127.0.0.1:8080       # a service already running here

On a shared VM the graph's speed moves by a third within minutes (docs/BENCHMARKS.md), so a ratio
of an end-to-end figure and a graph figure taken minutes apart measures the drift as much as the
overhead. Here one process alternates, round after round, --per-round calls of the pose graph alone
(onnxruntime fp32 at the service's settings: --threads intra-op threads, spinning off, batch 1, on
the same crop the service gets) with --per-round requests to the service at concurrency 1 (a
synchronous httpx client, as ``PoseClient`` is; one target per request, as the Python client sends
it by default: cut to the target's box + 16 px, raw uint16 depth and uint8 colour). It prints the
medians of the graph alone, of the service's own ``timing_ms`` stages and of the client's wall time,
the ratios end to end / graph and in-service inference / graph, and what lies outside the route
(client, HTTP, framework). Bounded: at most 100 rounds of 200 calls each; the service it starts
listens on 127.0.0.1 only and is stopped at the end.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

STAGES = ("decode", "preprocess", "queue", "inference", "postprocess", "total")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--artifacts", type=Path, default=ROOT / "artifacts" / "demo")
    ap.add_argument("--bop", type=Path, default=ROOT / "data" / "demo" / "test" / "000000", help="BOP scene folder")
    ap.add_argument("--im", type=int, default=0, help="image of the scene; its first known object is the target")
    ap.add_argument("--threads", type=int, default=2, help="intra-op threads of the graph and of the service")
    ap.add_argument("--rounds", type=int, default=12)
    ap.add_argument("--per-round", type=int, default=10, help="graph calls, then requests, per round")
    ap.add_argument("--url", help="a service on this machine (default: start one on artifacts)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if not (1 <= args.rounds <= 100 and 1 <= args.per_round <= 200):
        ap.error("need 1 <= --rounds <= 100 and 1 <= --per-round <= 200")

    import httpx
    from load_test import bop_targets, check_local

    from dclpose.clients.client import PoseTarget, build_pose_request
    from dclpose.clients.demo import running_service
    from dclpose.core.artifacts import read_manifest
    from dclpose.core.feature_cache import feature_path, read_features
    from dclpose.core.preprocess import preprocess_crop
    from dclpose.runtime.loading import load_network
    from dclpose.runtime.sessions import SessionConfig, cpu_summary

    manifest = read_manifest(args.artifacts)
    rgb, depth, cam, targets = bop_targets(args.bop, args.im, 100, set(manifest.objects))
    oid, mask = targets[0]
    form = build_pose_request(rgb, depth, cam.K, [PoseTarget(oid, mask)], depth_scale_mm=cam.depth_scale_mm)
    net = load_network(manifest, SessionConfig(args.threads, backend="onnxruntime", precision="fp32"))
    feats = read_features(feature_path(manifest.path(manifest.features_dir), oid))
    cloud = preprocess_crop(rgb, depth, cam.depth_scale_mm, mask, cam.K, feats.diameter_m, manifest.n_obs, seed=0)
    inputs = (cloud.points_norm[None], cloud.colors[None], feats.features[None], feats.points_norm[None])

    env = {"POSE_BACKEND": "onnxruntime", "POSE_PRECISION": "fp32"}  # the graph timed alone here
    ctx = (
        contextlib.nullcontext(args.url)
        if args.url
        else running_service(args.artifacts, args.threads, env=env, log=ROOT / "runs" / "graph_vs_service.log")
    )
    graph_s, wall_s, timing = [], [], []
    with ctx as url:
        check_local(url)
        with httpx.Client(base_url=url, timeout=30.0) as client:
            for _ in range(5):  # warm-up, both sides
                net.pose(*inputs)
                client.post("/v1/pose", files=form).raise_for_status()
            t_start = time.perf_counter()
            for _ in range(args.rounds):
                for _ in range(args.per_round):
                    t0 = time.perf_counter()
                    net.pose(*inputs)
                    graph_s.append(time.perf_counter() - t0)
                for _ in range(args.per_round):
                    t0 = time.perf_counter()
                    r = client.post("/v1/pose", files=form)
                    wall_s.append(time.perf_counter() - t0)
                    r.raise_for_status()
                    timing.append(r.json()["timing_ms"])
            seconds = time.perf_counter() - t_start

    graph = 1e3 * float(np.median(graph_s))
    e2e = 1e3 * float(np.median(wall_s))
    stages = {k: float(np.median([t[k] for t in timing])) for k in STAGES}
    outside = float(np.median([1e3 * w - t["total"] for w, t in zip(wall_s, timing)]))
    res = {
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": cpu_summary(),
        "object_id": int(oid),
        "rounds": args.rounds,
        "per_round": args.per_round,
        "seconds": round(seconds, 1),
        "graph_p50_ms": round(graph, 3),
        "graph_p90_ms": round(1e3 * float(np.percentile(graph_s, 90)), 3),
        "e2e_p50_ms": round(e2e, 3),
        "e2e_p99_ms": round(1e3 * float(np.percentile(wall_s, 99)), 3),
        "server_timing_p50_ms": {k: round(v, 3) for k, v in stages.items()},
        "outside_route_p50_ms": round(outside, 3),
        "e2e_over_graph": round(e2e / graph, 3),
        "inference_over_graph": round(stages["inference"] / graph, 3),
    }
    cmd = "python bench/graph_vs_service.py " + " ".join(argv if argv is not None else sys.argv[1:])
    print(f"{res['date']}, {res['machine']}; object {oid}, {args.rounds} rounds x {args.per_round}; `{cmd}`\n")
    print("| graph alone p50 (ms) | end to end p50 (ms) | p99 (ms) | e2e / graph | in-service inference / graph |")
    print("|---:|---:|---:|---:|---:|")
    print(
        f"| {graph:.2f} | {e2e:.2f} | {res['e2e_p99_ms']:.2f} | {res['e2e_over_graph']:.2f} | "
        f"{res['inference_over_graph']:.2f} |\n"
    )
    print("| " + " | ".join(STAGES) + " | outside the route (client, HTTP) |")
    print("|" + "---:|" * (len(STAGES) + 1))
    print("| " + " | ".join(f"{stages[k]:.2f}" for k in STAGES) + f" | {outside:.2f} |")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
