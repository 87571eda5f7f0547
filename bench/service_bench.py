"""Service benchmark on this machine: HTTP latency per object, throughput at several concurrencies
and batching settings, the HTTP overhead over a raw onnxruntime call measured in the same run,
cold start to ready, peak RSS, and an overload run (503s, no crash, memory bounded).

Usage:
    python bench/service_bench.py --artifacts artifacts/demo --data data/demo --split test \\
        --threads 2 --duration 30 --short-duration 10 --out runs/service_bench

Everything stays on 127.0.0.1 and is bounded: each load point runs for a fixed number of seconds
and at most --max-requests requests; every server this script starts is stopped at the end.
The requests are real test frames: for each object the first target of the split with at least
--min-px visible pixels, one target per request, as the Python client sends it by default (cut to
the target's box + 16 px with ``crop_offset_xy``, raw uint16 depth and uint8 colour; ``--no-crop``:
the whole frame as PNGs, what this script sent before 2026-12-24). Each server runs in its own process (as
deployed: ``python -m dclpose.service``); the load generator is one asyncio process on the same 2 cores,
so the figures include its cost, as any loopback benchmark does.

Steps, in order: (1) raw onnxruntime pose graph and preprocessing on the same crops, in this
process, with the server's thread count; (2) for each --configs entry MAX_BATCH:DELAY_MS, start
a server, time its cold start (spawn to /readyz 200), run concurrency 1, 4 and 16, read its
peak RSS (VmHWM), stop it; the first entry also times the raw graph again right after its
concurrency-1 point, and the end-to-end / raw ratio divides by the mean of the two (a shared host's
speed drifts within minutes; both are printed); (3) overload: a server with --overload-queue-limit, 48 clients.
Prints markdown tables and writes them with the raw numbers to --out (tables.md, results.json).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import subprocess
import sys
import time
from collections import Counter, defaultdict
from datetime import datetime, timezone
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from load_test import check_local  # noqa: E402

from dclpose.clients.client import PoseTarget, build_pose_request  # noqa: E402
from dclpose.clients.demo import free_port, service_command, stop_process  # noqa: E402
from dclpose.core.artifacts import read_manifest  # noqa: E402
from dclpose.core.bop.scene import BopSplit  # noqa: E402
from dclpose.core.feature_cache import feature_path, read_features  # noqa: E402
from dclpose.core.preprocess import preprocess_crop  # noqa: E402
from dclpose.runtime.sessions import cpu_summary  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MAX_DURATION_S = 120.0
CONCURRENCY = (1, 4, 16)
STAGES = ("decode", "preprocess", "queue", "inference", "postprocess", "total")


def object_frames(data: Path, split: str, obj_ids: list[int], min_px: int, crop: bool = True) -> dict[int, dict]:
    """Returns {obj_id: {"form", "arrays"}}: the first target of each object in the split, its form as
    the Python client builds it (``build_pose_request``: cut to the target's box + 16 px, raw uint16
    depth and uint8 colour) or, with ``crop=False``, the whole frame as PNGs."""
    found: dict[int, dict] = {}
    split_ = BopSplit(data, split)
    for sid in split_.scene_ids():
        scene = split_.scene(sid)
        for im in scene.im_ids():
            gts = scene.gt(im)
            for k, gt in enumerate(gts):
                if gt.obj_id in found or gt.obj_id not in obj_ids:
                    continue
                mask = scene.mask_visib(im, k)
                if mask.sum() < min_px:
                    continue
                cam = scene.camera(im)
                rgb, depth = scene.rgb(im), scene.depth_raw(im)
                kw = {} if crop else {"crop": False, "rgb_format": "png", "depth_format": "png"}
                target = [PoseTarget(gt.obj_id, mask)]
                scale = cam.depth_scale_mm
                form = build_pose_request(rgb, depth, cam.K, target, depth_scale_mm=scale, t_unit="mm", **kw)
                found[gt.obj_id] = {"form": form, "arrays": (rgb, depth, cam, mask)}
            if len(found) == len(obj_ids):
                return found
    missing = sorted(set(obj_ids) - set(found))
    if missing:
        sys.exit(f"no target with >= {min_px} visible pixels for objects {missing} in {data / split}")
    return found


def raw_onnxruntime(artifacts: Path, frames: dict[int, dict], threads: int, repeats: int) -> dict:
    """Median ms of preprocess_crop and of one batch-1 pose graph call per object, in this process."""
    from dclpose.runtime.loading import load_network
    from dclpose.runtime.sessions import SessionConfig

    manifest = read_manifest(artifacts)
    # the service's session settings (threads, spinning off), pinned to onnxruntime fp32
    net = load_network(manifest, SessionConfig(threads, backend="onnxruntime", precision="fp32"))
    out = {}
    for oid, fr in frames.items():
        feats = read_features(feature_path(manifest.path(manifest.features_dir), oid))
        rgb, depth, cam, mask = fr["arrays"]
        pre, pose = [], []
        for i in range(repeats + 3):
            t0 = time.perf_counter()
            cloud = preprocess_crop(
                rgb, depth, cam.depth_scale_mm, mask, cam.K, feats.diameter_m, manifest.n_obs, seed=i
            )
            t1 = time.perf_counter()
            net.pose(cloud.points_norm[None], cloud.colors[None], feats.features[None], feats.points_norm[None])
            t2 = time.perf_counter()
            if i >= 3:  # warm-up excluded
                pre.append(t1 - t0)
                pose.append(t2 - t1)
        out[oid] = {"preprocess_ms": 1e3 * float(np.median(pre)), "pose_graph_ms": 1e3 * float(np.median(pose))}
    return out


class Server:
    def __init__(
        self,
        artifacts: Path,
        threads: int,
        max_batch: int,
        delay_ms: float,
        queue_limit: int,
        log: Path,
        spinning: bool = False,
    ):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.cmd = service_command(
            artifacts,
            self.port,
            threads,
            *("--max-batch", str(max_batch), "--max-queue-delay-ms", str(delay_ms), "--queue-limit", str(queue_limit)),
            *("--log-format", "text", "--log-level", "WARNING"),
        )
        self.log = log
        self.env = {**os.environ, "POSE_ORT_SPINNING": "true" if spinning else "false"}
        self.proc: subprocess.Popen | None = None

    def start(self, timeout_s: float = 60.0) -> float:
        """Starts the server; returns seconds from spawn to the first /readyz 200."""
        with open(self.log, "ab") as log:
            t0 = time.perf_counter()
            self.proc = subprocess.Popen(self.cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=self.env)
        deadline = t0 + timeout_s
        with httpx.Client(timeout=1.0) as c:
            while time.perf_counter() < deadline:
                if self.proc.poll() is not None:
                    sys.exit(f"the server exited with {self.proc.returncode}; see {self.log}")
                try:
                    if c.get(self.url + "/readyz").status_code == 200:
                        return time.perf_counter() - t0
                except httpx.TransportError:
                    pass
                time.sleep(0.02)
        self.stop()
        sys.exit(f"the server was not ready after {timeout_s} s; see {self.log}")

    def rss_mb(self) -> dict:
        status = Path(f"/proc/{self.proc.pid}/status").read_text()
        vals = {
            line.split(":")[0]: int(line.split()[1])
            for line in status.splitlines()
            if line.startswith(("VmRSS", "VmHWM"))
        }
        return {"rss_mb": vals["VmRSS"] / 1024, "peak_rss_mb": vals["VmHWM"] / 1024}

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self) -> None:
        if self.alive():
            stop_process(self.proc, 15)


async def load(url: str, forms: list[tuple[int, dict]], clients: int, duration_s: float, max_requests: int) -> dict:
    """Closed loop: each client posts the forms round robin until the time or request budget ends."""
    stats = {"status": Counter(), "lat": defaultdict(list), "server": defaultdict(list), "targets": 0}
    budget = [max_requests]
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    async with httpx.AsyncClient(base_url=url, timeout=60, limits=limits) as client:
        for _oid, form in forms:  # warm-up: one request per frame, untimed
            r = await client.post("/v1/pose", files=form)
            if r.status_code != 200:
                sys.exit(f"warm-up request failed: {r.status_code} {r.text[:300]}")
        stop_at = time.perf_counter() + duration_s

        async def worker(i: int) -> None:
            k = i
            while time.perf_counter() < stop_at and budget[0] > 0:
                budget[0] -= 1
                oid, form = forms[k % len(forms)]
                k += 1
                t0 = time.perf_counter()
                try:
                    r = await client.post("/v1/pose", files=form)
                    status = r.status_code
                except httpx.HTTPError as e:
                    r, status = None, type(e).__name__
                dt = time.perf_counter() - t0
                stats["status"][status] += 1
                if status == 200:
                    body = r.json()
                    stats["lat"][oid].append(dt * 1e3)
                    stats["targets"] += len(body["results"])
                    for name, v in body["timing_ms"].items():
                        stats["server"][name].append(v)
                elif status == 503 and r is not None:
                    await asyncio.sleep(min(float(r.headers.get("retry-after", 1)), 0.2))

        t0 = time.perf_counter()
        await asyncio.gather(*(worker(i) for i in range(clients)))
        wall = time.perf_counter() - t0
    all_lat = np.concatenate([np.asarray(v) for v in stats["lat"].values()]) if stats["lat"] else np.zeros(0)
    pct = lambda a, q: round(float(np.percentile(a, q)), 2) if len(a) else None  # noqa: E731
    return {
        "clients": clients,
        "wall_s": round(wall, 2),
        "requests_ok": int(len(all_lat)),
        "status_counts": {str(k): v for k, v in stats["status"].items()},
        "requests_per_s": round(len(all_lat) / wall, 2),
        "targets_per_s": round(stats["targets"] / wall, 2),
        "p50_ms": pct(all_lat, 50),
        "p99_ms": pct(all_lat, 99),
        "max_ms": pct(all_lat, 100),
        "per_object": {
            oid: {"n": len(v), "p50_ms": pct(v, 50), "p99_ms": pct(v, 99)} for oid, v in sorted(stats["lat"].items())
        },
        "server_timing_ms_mean": {k: round(float(np.mean(v)), 3) for k, v in stats["server"].items()},
    }


def md_table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---:" if i else "---" for i in range(len(header))) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    ap.add_argument("--artifacts", type=Path, default=ROOT / "artifacts" / "demo", help="exported model folder")
    ap.add_argument("--data", type=Path, required=True, help="BOP dataset root of the query frames")
    ap.add_argument("--split", default="test")
    ap.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads of each server")
    ap.add_argument(
        "--configs",
        default="1:0,4:2,8:4",
        help="batching settings to compare, MAX_BATCH:MAX_QUEUE_DELAY_MS comma-separated; "
        "the first one also gives the per-object table",
    )
    ap.add_argument(
        "--spin-modes",
        nargs="+",
        choices=("on", "off"),
        default=["off"],
        help="onnxruntime intra-op spinning of the servers (POSE_ORT_SPINNING); each --configs entry "
        "runs once per mode",
    )
    ap.add_argument("--duration", type=float, default=30.0, help="seconds of the concurrency-16 point (max 120)")
    ap.add_argument("--short-duration", type=float, default=10.0, help="seconds of the concurrency 1 and 4 points")
    ap.add_argument("--max-requests", type=int, default=20000, help="request cap of every load point")
    ap.add_argument("--overload-queue-limit", type=int, default=8, help="queue limit of the overload server")
    ap.add_argument("--overload-clients", type=int, default=48)
    ap.add_argument("--overload-duration", type=float, default=15.0)
    ap.add_argument("--repeats", type=int, default=50, help="timed raw onnxruntime calls per object")
    ap.add_argument("--min-px", type=int, default=400, help="visible pixels of the chosen target per object")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "service_bench")
    ap.add_argument(
        "--no-crop",
        dest="crop",
        action="store_false",
        help="send whole frames as PNGs (the figures before 2026-12-24) instead of what the Python client "
        "sends by default (the target's box + 16 px, raw uint16 depth and uint8 colour)",
    )
    args = ap.parse_args(argv)
    if not (
        0 < args.duration <= MAX_DURATION_S
        and 0 < args.short_duration <= MAX_DURATION_S
        and 0 < args.overload_duration <= MAX_DURATION_S
        and 1 <= args.overload_clients <= 64
    ):
        ap.error(f"durations must be in (0, {MAX_DURATION_S}] s and overload clients in [1, 64]")
    configs = [tuple(float(x) for x in c.split(":")) for c in args.configs.split(",")]
    args.out.mkdir(parents=True, exist_ok=True)

    manifest = read_manifest(args.artifacts)
    obj_ids = sorted(manifest.objects)
    sent = "the Python client's default request (crop, raw arrays)" if args.crop else "whole frames as PNGs"
    print(f"frames: one target per object from {args.data / args.split}, sent as {sent}", flush=True)
    frames = object_frames(args.data, args.split, obj_ids, args.min_px, args.crop)
    forms = [(oid, frames[oid]["form"]) for oid in obj_ids]

    print(f"raw onnxruntime, {args.threads} threads, {args.repeats} calls per object", flush=True)
    raw = raw_onnxruntime(args.artifacts, frames, args.threads, args.repeats)
    raw_pose = float(np.median([r["pose_graph_ms"] for r in raw.values()]))
    raw_pre = float(np.median([r["preprocess_ms"] for r in raw.values()]))

    results = {
        "machine": {
            "node": platform.node(),
            "cpus": len(os.sched_getaffinity(0)),
            "cpu": cpu_summary(),
            "processor": platform.processor() or platform.machine(),
            "python": platform.python_version(),
        },
        "date_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "args": {k: str(v) for k, v in vars(args).items()},
        "raw": raw,
        "configs": [],
    }
    for (max_batch, delay), spin in [(c, m) for c in configs for m in args.spin_modes]:
        srv = Server(
            args.artifacts,
            args.threads,
            int(max_batch),
            delay,
            64,
            args.out / f"server_b{int(max_batch)}_d{delay:g}_spin{spin}.log",
            spinning=spin == "on",
        )
        print(f"server max_batch={int(max_batch)} delay={delay:g} ms spinning {spin}", flush=True)
        cold = srv.start()
        try:
            entry = {
                "max_batch": int(max_batch),
                "delay_ms": delay,
                "spinning": spin,
                "cold_start_s": round(cold, 2),
                "points": [],
            }
            for c in CONCURRENCY:
                dur = args.duration if c == 16 else args.short_duration
                point = asyncio.run(load(srv.url, forms, c, dur, args.max_requests))
                entry["points"].append(point)
                print(
                    f"  c={c}: {point['requests_per_s']} req/s p50 {point['p50_ms']} ms p99 {point['p99_ms']} ms "
                    f"status {point['status_counts']}",
                    flush=True,
                )
                if c == 1 and not results["configs"]:  # the raw graph again, right after (the server idles)
                    results["raw_after_c1"] = raw_onnxruntime(args.artifacts, frames, args.threads, args.repeats)
            entry.update(srv.rss_mb())
        finally:
            srv.stop()
        results["configs"].append(entry)

    print(f"overload: queue limit {args.overload_queue_limit}, {args.overload_clients} clients", flush=True)
    first_batch, first_delay = configs[0]
    srv = Server(
        args.artifacts,
        args.threads,
        int(first_batch),
        first_delay,
        args.overload_queue_limit,
        args.out / "server_overload.log",
        spinning=args.spin_modes[0] == "on",
    )
    srv.start()
    try:
        before = srv.rss_mb()
        point = asyncio.run(load(srv.url, forms, args.overload_clients, args.overload_duration, args.max_requests))
        after = srv.rss_mb()
        with httpx.Client(timeout=5) as c:
            ready_after = c.get(srv.url + "/readyz").status_code
        results["overload"] = {
            **point,
            "rss_before_mb": before["rss_mb"],
            "rss_after_mb": after["rss_mb"],
            "peak_rss_mb": after["peak_rss_mb"],
            "alive_after": srv.alive(),
            "readyz_after": ready_after,
        }
    finally:
        srv.stop()

    # ---------------------------------------------------------------- tables
    base = results["configs"][0]
    c1 = base["points"][0]

    def obj_row(oid):
        o = c1["per_object"].get(oid)
        if not o:
            return [oid, "no answer", "", f"{raw[oid]['preprocess_ms']:.2f}", f"{raw[oid]['pose_graph_ms']:.2f}", ""]
        return [
            oid,
            o["p50_ms"],
            o["p99_ms"],
            f"{raw[oid]['preprocess_ms']:.2f}",
            f"{raw[oid]['pose_graph_ms']:.2f}",
            f"{o['p50_ms'] / raw[oid]['pose_graph_ms']:.2f}",
        ]

    per_obj = md_table(
        [
            "object",
            "HTTP p50 (ms)",
            "HTTP p99 (ms)",
            "raw preprocess (ms)",
            "raw pose graph (ms)",
            "HTTP p50 / raw pose graph",
        ],
        [obj_row(oid) for oid in obj_ids],
    )
    conc = md_table(
        [
            "max batch",
            "delay (ms)",
            "ORT spinning",
            "clients",
            "requests/s",
            "p50 (ms)",
            "p99 (ms)",
            "errors",
            "cold start (s)",
            "peak RSS (MB)",
        ],
        [
            [
                e["max_batch"],
                f"{e['delay_ms']:g}",
                e["spinning"],
                p["clients"],
                p["requests_per_s"],
                p["p50_ms"],
                p["p99_ms"],
                sum(v for k, v in p["status_counts"].items() if k != "200"),
                e["cold_start_s"],
                f"{e['peak_rss_mb']:.0f}",
            ]
            for e in results["configs"]
            for p in e["points"]
        ],
    )
    ov = results["overload"]
    overload = md_table(
        [
            "clients",
            "queue limit",
            "seconds",
            "200",
            "503",
            "other",
            "RSS before / after / peak (MB)",
            "alive after",
            "/readyz after",
        ],
        [
            [
                ov["clients"],
                args.overload_queue_limit,
                ov["wall_s"],
                ov["status_counts"].get("200", 0),
                ov["status_counts"].get("503", 0),
                sum(v for k, v in ov["status_counts"].items() if k not in ("200", "503")),
                f"{ov['rss_before_mb']:.0f} / {ov['rss_after_mb']:.0f} / {ov['peak_rss_mb']:.0f}",
                ov["alive_after"],
                ov["readyz_after"],
            ]
        ],
    )
    c1_p50 = c1["p50_ms"]
    # a shared host drifts within minutes: the ratio takes the raw graph measured just before the
    # servers started and just after the concurrency-1 point, and says how far the two were apart
    raw_after = float(np.median([r["pose_graph_ms"] for r in results["raw_after_c1"].values()]))
    raw_mean = 0.5 * (raw_pose + raw_after)
    overhead = (
        f"HTTP overhead at concurrency 1 (max batch {base['max_batch']}, spinning {base['spinning']}): "
        f"p50 {c1_p50} ms end to end vs {raw_mean:.2f} ms raw pose graph (the mean of {raw_pose:.2f} before "
        f"and {raw_after:.2f} after, medians over objects) + {raw_pre:.2f} ms preprocessing in "
        f"this process: end-to-end / pose graph = {c1_p50 / raw_mean:.2f}, "
        f"end-to-end / (preprocessing + pose graph) = {c1_p50 / (raw_mean + raw_pre):.2f}."
    )
    m = results["machine"]
    head = (
        f"{results['date_utc']}, {m['node']} ({m['cpu']}; {m['cpus']} CPUs, {m['processor']}, Python "
        f"{m['python']}), server threads {args.threads}; requests: {sent}; command: `python bench/service_bench.py "
        f"{' '.join(argv if argv is not None else sys.argv[1:])}`"
    )
    stages = md_table(
        ["max batch", "delay (ms)", "ORT spinning", "clients", *STAGES],
        [
            [
                e["max_batch"],
                f"{e['delay_ms']:g}",
                e["spinning"],
                p["clients"],
                *[p["server_timing_ms_mean"].get(k, "") for k in STAGES],
            ]
            for e in results["configs"]
            for p in e["points"]
        ],
    )
    text = (
        "\n\n".join(
            [
                head,
                "Per object, concurrency 1:",
                per_obj,
                overhead,
                "Server stages (mean ms per request, from the answers' timing_ms):",
                stages,
                "Concurrency and batching:",
                conc,
                "Overload:",
                overload,
            ]
        )
        + "\n"
    )
    print(text)
    (args.out / "tables.md").write_text(text)
    (args.out / "results.json").write_text(json.dumps(results, indent=2, default=str) + "\n")
    return 0


if __name__ == "__main__":
    check_local("http://127.0.0.1")
    sys.exit(main())
