"""Closed-loop load test of a pose service on this machine (127.0.0.1 only, bounded).

Usage:
    python -m dclpose.service --model-dir artifacts/demo --max-batch 1 &          # the server under test
    python bench/load_test.py --url http://127.0.0.1:8080 --clients 4 --duration 30
    python bench/load_test.py --clients 8 --duration 60 --targets 3 --out runs/load_b1.json
    python bench/load_test.py --bop data/demo/test/000000 --im 0 --clients 2 --duration 20
    # one command: start a server, measure accepted objects/s at 4 clients and at 3x overload
    python bench/load_test.py --serve artifacts/demo --bop data/demo/test/000000 --per-target \\
        --clients 4 --overload 3 --duration 15 --out runs/overload.json

N clients each send POST /v1/pose back to back (closed loop) until --duration seconds or
--max-requests requests, whichever comes first (both are capped: 600 s, 100,000 requests, 64
clients per phase). The frame is synthetic by default (a flat patch, sized to the object's
diameter, facing the camera at 0.5 m in a 320 x 240 image; --targets copies of it per request) or
a real BOP frame (--bop SCENE_DIR --im N: every object with at least --min-px visible pixels, in one
request, or one request per object with --per-target, sent round robin).

Requests are built once, before the clock starts, by the Python client's ``build_pose_request``:
by default cut to the targets' union box + 16 px with ``crop_offset_xy`` and raw uint16 depth
(``--no-crop`` sends the whole frame, ``--depth-format png`` a 16-bit PNG, ``--rgb-format png`` a
colour PNG). The client-side encoding
is therefore not in the figures (bench/decode_bench.py measures it).

A client answered 503 waits the answer's Retry-After, at most --retry-cap-s, and sends again (what
a real client's retry does; the 503 is counted, not retried inside the count).

``--serve ARTIFACTS`` starts ``python -m dclpose.service`` on a free 127.0.0.1 port for the run
(``--threads``, ``--queue-limit``: default clients x targets per request, so the N-client phase is
never refused) and stops it at the end; ``--overload F`` then runs a second phase with F x N clients
against the same server. Prints, per phase, accepted requests and objects (targets answered 200)
per second, client latency percentiles, the server's own timing_ms means, the status counts and,
for a server on this machine (--serve, or --server-pid), the server process's CPU time per answered
object and, under overload, an estimate of its CPU time per refusal (the overload phase's CPU beyond
its answered objects at the first phase's cost, over its 503s: CPU time, unlike the rates, holds up on
a shared machine); --out also writes them as JSON. To compare batching settings, restart the server with other
--max-batch / --max-queue-delay-ms values and rerun with the same arguments.
"""

from __future__ import annotations

import argparse
import asyncio
import ipaddress
import json
import os
import socket
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path
from urllib.parse import urlparse

import httpx
import numpy as np

from dclpose.clients.client import encode_multipart
from dclpose.core.imageio import encode_depth, encode_mask, encode_rgb
from dclpose.runtime.sessions import cpu_summary

MAX_DURATION_S = 600.0
MAX_REQUESTS = 100_000
MAX_CLIENTS = 64
ROOT = Path(__file__).resolve().parents[1]


def check_local(url: str) -> None:
    """Exits unless url points at this machine's loopback interface."""
    host = urlparse(url).hostname or ""
    try:
        addrs = {info[4][0] for info in socket.getaddrinfo(host, None)}
    except socket.gaierror:
        sys.exit(f"cannot resolve {host!r}")
    if not addrs or not all(ipaddress.ip_address(a.split("%")[0]).is_loopback for a in addrs):
        sys.exit(f"refusing {url}: this load test only targets 127.0.0.1 / localhost")


def synthetic_arrays(object_id: int, diameter_mm: float, n_targets: int):
    """Returns (rgb, depth uint16 mm, K, mask) of a flat patch of side diameter / 2 at 0.5 m."""
    H, W, f, z_mm = 240, 320, 600.0, 500
    side = max(8, int(round(0.5 * diameter_mm * f / z_mm)))
    r0, c0 = (H - side) // 2, (W - side) // 2
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    depth = np.zeros((H, W), np.uint16)
    depth[r0 : r0 + side, c0 : c0 + side] = z_mm
    K = np.array([[f, 0.0, (W - 1) / 2], [0.0, f, (H - 1) / 2], [0.0, 0.0, 1.0]])
    return rgb, depth, K, depth > 0


def synthetic_frame(object_id: int, diameter_mm: float, n_targets: int):
    """Returns (request spec, files) of the synthetic frame, whole (the encoded parts as bytes)."""
    rgb, depth, K, mask = synthetic_arrays(object_id, diameter_mm, n_targets)
    spec = {
        "K": K.reshape(-1).tolist(),
        "depth_unit": "scaled",
        "depth_scale_mm": 1.0,
        "targets": [{"object_id": object_id, "mask": "mask_0"}] * n_targets,
        "options": {"t_unit": "mm"},
    }
    return spec, {"rgb": encode_rgb(rgb), "depth": encode_depth(depth), "mask_0": encode_mask(mask)}


def bop_targets(scene_dir: Path, im_id: int, min_px: int, known: set[int]):
    """Returns (rgb, depth raw, camera, [(obj_id, mask)]) of one BOP frame: every visible known object."""
    from dclpose.core.bop.scene import BopScene

    scene = BopScene(scene_dir)
    cam = scene.camera(im_id)
    targets = []
    for k, gt in enumerate(scene.gt(im_id)):
        m = scene.mask_visib(im_id, k)
        if gt.obj_id in known and m.sum() >= min_px:
            targets.append((gt.obj_id, m))
    if not targets:
        sys.exit(f"no known object with >= {min_px} visible pixels in {scene_dir} image {im_id}")
    return scene.rgb(im_id), scene.depth_raw(im_id), cam, targets


def multipart(spec: dict, files: dict[str, bytes]) -> dict:
    out = {"request": (None, json.dumps(spec), "application/json")}
    out.update({name: (f"{name}.png", data, "image/png") for name, data in files.items()})
    return out


def client_forms(args, usable: list[dict]) -> list[dict]:
    """Returns the multipart forms the clients send (round robin), built by the Python client."""
    from dclpose.clients.client import PoseTarget, build_pose_request

    kw = dict(t_unit="mm", crop=args.crop, depth_format=args.depth_format, rgb_format=args.rgb_format)
    if args.bop:
        rgb, depth, cam, targets = bop_targets(Path(args.bop), args.im, args.min_px, {o["object_id"] for o in usable})
        groups = [[t] for t in targets] if args.per_target else [targets]
        return [
            build_pose_request(
                rgb, depth, cam.K, [PoseTarget(o, m) for o, m in g], depth_scale_mm=cam.depth_scale_mm, **kw
            )
            for g in groups
        ]
    obj = next((o for o in usable if o["object_id"] == args.object_id), usable[0])
    rgb, depth, K, mask = synthetic_arrays(obj["object_id"], obj["diameter_mm"], args.targets)
    targets = [PoseTarget(obj["object_id"], "mask_0")] * args.targets
    return [build_pose_request(rgb, depth, K, targets, depth_scale_mm=1.0, masks={"mask_0": mask}, **kw)]


async def worker(
    client: httpx.AsyncClient,
    forms: list[tuple[bytes, str]],
    k: int,
    stop_at: float,
    budget: list[int],
    stats: dict,
    headers: dict,
    retry_cap_s: float,
) -> None:
    while time.perf_counter() < stop_at and budget[0] > 0:
        budget[0] -= 1
        body, ctype = forms[k % len(forms)]
        k += 1
        t0 = time.perf_counter()
        try:  # the body encoded once, as PoseClient sends it (encode_multipart)
            r = await client.post("/v1/pose", content=body, headers={**headers, "Content-Type": ctype})
            status = r.status_code
        except httpx.HTTPError as e:
            status = type(e).__name__
            r = None
        dt = time.perf_counter() - t0
        stats["status"][status] += 1
        if status == 200:
            body = r.json()
            stats["latency"].append(dt)
            stats["targets"] += sum(t.get("R") is not None for t in body["results"])
            for key, v in body["timing_ms"].items():
                stats["server"].setdefault(key, []).append(v)
        elif status == 503 and r is not None:
            stats["refused_latency"].append(dt)
            await asyncio.sleep(min(float(r.headers.get("retry-after", 1)), retry_cap_s))


async def phase(url: str, forms: list[tuple[bytes, str]], clients: int, args, headers: dict) -> dict:
    """One closed-loop phase of ``clients`` clients; returns its summary."""
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    async with httpx.AsyncClient(base_url=url, timeout=60, limits=limits) as client:
        stats = {"status": Counter(), "latency": [], "refused_latency": [], "targets": 0, "server": {}}
        budget = [args.max_requests]
        cpu0 = process_cpu_s(args.server_pid)
        client_cpu0 = time.process_time()  # this load generator's own CPU: it shares the machine
        t0 = time.perf_counter()
        stop_at = t0 + args.duration
        await asyncio.gather(
            *(worker(client, forms, i, stop_at, budget, stats, headers, args.retry_cap_s) for i in range(clients))
        )
        wall = time.perf_counter() - t0
        cpu = None if cpu0 is None else process_cpu_s(args.server_pid) - cpu0
        client_cpu = time.process_time() - client_cpu0
    lat = np.asarray(stats["latency"]) * 1e3
    ref = np.asarray(stats["refused_latency"]) * 1e3
    ok = len(lat)

    def pct(a):
        return {
            name: (round(float(np.percentile(a, q)), 2) if len(a) else None)
            for name, q in (("p50", 50), ("p90", 90), ("p99", 99), ("max", 100))
        }

    return {
        "clients": clients,
        "wall_s": round(wall, 3),
        "requests_ok": ok,
        "status_counts": {str(k): v for k, v in stats["status"].items()},
        "requests_per_s": round(ok / wall, 3),
        "objects_per_s": round(stats["targets"] / wall, 3),
        "objects_ok": stats["targets"],
        "server_cpu_s": None if cpu is None else round(cpu, 3),
        "client_cpu_s": round(client_cpu, 3),  # the load generator's (same machine): cores it took from the server
        "server_cpu_ms_per_object": None
        if cpu is None or not stats["targets"]
        else round(1e3 * cpu / stats["targets"], 2),
        "latency_ms": pct(lat),
        "refused_latency_ms": pct(ref),
        "server_timing_ms_mean": {k: round(float(np.mean(v)), 3) for k, v in stats["server"].items()},
    }


def _stat(pid: int) -> list[str] | None:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None


def process_cpu_s(pid: int | None) -> float | None:
    """Returns the CPU seconds (user + system) process ``pid`` and its live descendants have used
    (a server of several worker processes: ``dclpose serve --workers N``), None without one."""
    if pid is None:
        return None
    stats = {int(d): _stat(int(d)) for d in os.listdir("/proc") if d.isdigit()}
    children: dict[int, list[int]] = {}
    for p, st in stats.items():
        if st is not None:
            children.setdefault(int(st[1]), []).append(p)
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        st = stats.get(p) or _stat(p)
        if st is not None:
            total += int(st[11]) + int(st[12])
        todo.extend(children.get(p, []))
    return total / os.sysconf("SC_CLK_TCK")


def start_server(args, queue_limit: int) -> tuple[subprocess.Popen, str, Path]:
    """Starts ``python -m dclpose.service`` on a free 127.0.0.1 port; returns (process, url, log)."""
    from dclpose.clients.demo import free_port, service_command

    port = free_port()
    url = f"http://127.0.0.1:{port}"
    cmd = service_command(
        args.serve,
        port,
        args.threads,
        *("--queue-limit", str(queue_limit), "--log-format", "text", "--log-level", "WARNING"),
    )
    log = Path(args.server_log)
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "ab") as f:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT, env=dict(os.environ))
    deadline = time.monotonic() + 120
    with httpx.Client(timeout=1.0) as c:
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                sys.exit(f"the server exited with {proc.returncode}; see {log}")
            try:
                if c.get(url + "/readyz").status_code == 200:
                    return proc, url, log
            except httpx.TransportError:
                pass
            time.sleep(0.05)
    proc.kill()
    sys.exit(f"the server was not ready after 120 s; see {log}")


async def run(args, url: str) -> dict:
    headers = {"Authorization": f"Bearer {args.api_key}"} if args.api_key else {}
    async with httpx.AsyncClient(base_url=url, timeout=30) as client:
        # a server of several processes (--workers) is ready per process: give them all a minute
        deadline = time.monotonic() + 60.0
        while (ready := await client.get("/readyz")).status_code != 200 and time.monotonic() < deadline:
            await asyncio.sleep(0.2)
        if ready.status_code != 200:
            sys.exit(f"{url}/readyz answered {ready.status_code}: {ready.text[:200]}")
        objs = (await client.get("/v1/objects", headers=headers)).json()["objects"]
        usable = [o for o in objs if o["available"]]
        if not usable:
            sys.exit("the service has no usable object")
        forms = client_forms(args, usable)
        for i in range(max(args.warmup, len(forms))):
            r = await client.post("/v1/pose", files=forms[i % len(forms)], headers=headers)
            if r.status_code != 200:
                sys.exit(f"warm-up request failed: {r.status_code} {r.text[:300]}")
    encoded = [encode_multipart(f) for f in forms]  # (body, Content-Type), as PoseClient sends them
    n_targets = [len(json.loads(f["request"][1])["targets"]) for f in forms]
    sizes = [sum(len(p[1]) for name, p in f.items() if name != "request") for f in forms]
    summary = {
        "url": url,
        "crop": args.crop,
        "depth_format": args.depth_format,
        "rgb_format": args.rgb_format,
        "requests": len(forms),
        "targets_per_request": n_targets,
        "image_bytes_per_request": sizes,
        "phases": [await phase(url, encoded, args.clients, args, headers)],
    }
    if args.overload > 1:
        n = min(MAX_CLIENTS, int(round(args.overload * args.clients)))
        summary["phases"].append(await phase(url, encoded, n, args, headers))
        first, over = summary["phases"]
        refused = over["status_counts"].get("503", 0)
        if first["server_cpu_ms_per_object"] is not None and refused:
            # the overload phase's server CPU beyond what its answered objects cost at the first phase's rate
            extra_ms = 1e3 * over["server_cpu_s"] - first["server_cpu_ms_per_object"] * over["objects_ok"]
            over["server_cpu_ms_per_refusal_est"] = round(extra_ms / refused, 2)
    return summary


def table(summary: dict) -> str:
    head = (
        "| clients | seconds | 200 | 503 | other | accepted requests/s | accepted objects/s "
        "| p50 (ms) | p99 (ms) | 503 p50 (ms) | server CPU ms / object | server CPU ms / 503 (est.) "
        "| client CPU (cores) |"
    )
    lines = [head, "|" + "---:|" * 13]
    for p in summary["phases"]:
        c = p["status_counts"]
        other = sum(v for k, v in c.items() if k not in ("200", "503"))
        lines.append(
            f"| {p['clients']} | {p['wall_s']:.1f} | {c.get('200', 0)} | {c.get('503', 0)} | {other} | "
            f"{p['requests_per_s']:.2f} | {p['objects_per_s']:.2f} | {p['latency_ms']['p50']} | "
            f"{p['latency_ms']['p99']} | {p['refused_latency_ms']['p50']} | {p['server_cpu_ms_per_object']} | "
            f"{p.get('server_cpu_ms_per_refusal_est', '')} | {p['client_cpu_s'] / p['wall_s']:.2f} |"
        )
    return "\n".join(lines)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--url", default="http://127.0.0.1:8080", help="the service (ignored with --serve)")
    p.add_argument("--serve", type=Path, help="start a service on this artefact folder for the run (127.0.0.1)")
    p.add_argument("--threads", type=int, default=2, help="--serve: onnxruntime threads of the server")
    p.add_argument("--queue-limit", type=int, help="--serve: POSE_QUEUE_LIMIT (default clients x targets)")
    p.add_argument("--server-log", default=str(ROOT / "runs" / "load_test_server.log"), help="--serve: its log")
    p.add_argument(
        "--server-pid",
        type=int,
        help="a server on this machine to read CPU time from (/proc; --serve: the one started)",
    )
    p.add_argument("--clients", type=int, default=2)
    p.add_argument("--overload", type=float, default=1.0, help="then run this many times --clients (e.g. 3)")
    p.add_argument("--duration", type=float, default=10.0, help="seconds per phase (at most 600)")
    p.add_argument("--max-requests", type=int, default=1000, help="per phase, at most 100000")
    p.add_argument("--warmup", type=int, default=2, help="untimed requests first (at least one per request)")
    p.add_argument("--targets", type=int, default=1, help="targets per request (synthetic frame)")
    p.add_argument("--object-id", type=int, help="object of the synthetic frame (default: the first usable)")
    p.add_argument("--bop", help="a BOP scene folder to take the frame from instead")
    p.add_argument("--im", type=int, default=0)
    p.add_argument("--min-px", type=int, default=100)
    p.add_argument("--per-target", action="store_true", help="--bop: one request per object, round robin")
    p.add_argument("--no-crop", dest="crop", action="store_false", help="send the whole frame (no crop)")
    p.add_argument("--depth-format", choices=("npy", "png"), default="npy", help="uint16 depth as .npy or PNG")
    p.add_argument("--rgb-format", choices=("npy", "png", "jpg"), default="npy", help="colour: uint8 .npy, PNG or JPEG")
    p.add_argument("--retry-cap-s", type=float, default=1.0, help="longest wait on a 503's Retry-After")
    p.add_argument("--api-key")
    p.add_argument("--out", help="also write the summary as JSON here")
    args = p.parse_args(argv)
    if not (
        1 <= args.clients <= MAX_CLIENTS
        and 1 <= args.overload * args.clients <= MAX_CLIENTS
        and 0 < args.duration <= MAX_DURATION_S
        and 1 <= args.max_requests <= MAX_REQUESTS
        and 1 <= args.targets <= 64
        and 0 <= args.retry_cap_s <= 60
    ):
        p.error(
            f"need 1 <= clients (x overload) <= {MAX_CLIENTS}, 0 < duration <= {MAX_DURATION_S}, "
            f"1 <= max-requests <= {MAX_REQUESTS}, 1 <= targets <= 64, 0 <= retry-cap-s <= 60"
        )
    if args.serve is None:
        check_local(args.url)
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    proc = None
    url = args.url
    if args.serve is not None:
        per_request = args.targets
        if args.bop:  # the frame's visible objects of the model, all in one request unless --per-target
            from dclpose.core.artifacts import read_manifest

            known = {int(o) for o in read_manifest(args.serve).objects}
            per_request = 1 if args.per_target else len(bop_targets(Path(args.bop), args.im, args.min_px, known)[3])
        limit = args.queue_limit or args.clients * per_request
        proc, url, log = start_server(args, limit)
        args.server_pid = proc.pid
        print(f"server {url} (queue limit {limit} targets, {args.threads} threads), log {log}", flush=True)
    try:
        summary = asyncio.run(run(args, url))
    finally:
        if proc is not None:
            from dclpose.clients.demo import stop_process

            stop_process(proc, 15)
    if proc is not None:
        summary["server"] = {"queue_limit": limit, "threads": args.threads, "artifacts": str(args.serve)}
    summary["load_average"] = os.getloadavg()
    summary["machine"] = cpu_summary()
    print(json.dumps(summary, indent=2))
    print(table(summary))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(summary, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
