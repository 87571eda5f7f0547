"""Closed-loop load test of a running pose service on this machine (127.0.0.1 only, bounded).

Usage:
    python -m dclpose.service --model-dir artifacts/demo --max-batch 1 &          # the server under test
    python bench/load_test.py --url http://127.0.0.1:8080 --clients 4 --duration 30
    python bench/load_test.py --clients 8 --duration 60 --targets 3 --out runs/load_b1.json
    python bench/load_test.py --bop data/demo/test/000000 --im 0 --clients 2 --duration 20

N clients each send POST /v1/pose back to back (closed loop) until --duration seconds or
--max-requests requests, whichever comes first (both are capped: 600 s, 100,000 requests, 64
clients). The frame is synthetic by default (a flat patch, sized to the object's diameter, facing
the camera at 0.5 m; --targets copies of it per request) or a real BOP frame (--bop SCENE_DIR
--im N: every object with at least --min-px visible pixels). Prints throughput (requests and
targets per second), client latency percentiles, the server's own timing_ms means and the status
counts; --out also writes them as JSON. To compare batching settings, restart the server with
other --max-batch / --max-queue-delay-ms values and rerun with the same arguments.
"""

from __future__ import annotations

import argparse
import asyncio
import ipaddress
import json
import socket
import sys
import time
from collections import Counter
from pathlib import Path
from urllib.parse import urlparse

import httpx
import numpy as np

from dclpose.core.imageio import encode_depth, encode_mask, encode_rgb

MAX_DURATION_S = 600.0
MAX_REQUESTS = 100_000
MAX_CLIENTS = 64


def check_local(url: str) -> None:
    """Exits unless url points at this machine's loopback interface."""
    host = urlparse(url).hostname or ""
    try:
        addrs = {info[4][0] for info in socket.getaddrinfo(host, None)}
    except socket.gaierror:
        sys.exit(f"cannot resolve {host!r}")
    if not addrs or not all(ipaddress.ip_address(a.split("%")[0]).is_loopback for a in addrs):
        sys.exit(f"refusing {url}: this load test only targets 127.0.0.1 / localhost")


def synthetic_frame(object_id: int, diameter_mm: float, n_targets: int):
    """Returns (request spec, files) of a flat patch of side diameter / 2 at 0.5 m (640x480-like K)."""
    H, W, f, z_mm = 240, 320, 600.0, 500
    side = max(8, int(round(0.5 * diameter_mm * f / z_mm)))
    r0, c0 = (H - side) // 2, (W - side) // 2
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    depth = np.zeros((H, W), np.uint16)
    depth[r0 : r0 + side, c0 : c0 + side] = z_mm
    mask = depth > 0
    K = [f, 0.0, (W - 1) / 2, 0.0, f, (H - 1) / 2, 0.0, 0.0, 1.0]
    spec = {
        "K": K,
        "depth_unit": "scaled",
        "depth_scale_mm": 1.0,
        "targets": [{"object_id": object_id, "mask": "mask_0"}] * n_targets,
        "options": {"t_unit": "mm"},
    }
    return spec, {"rgb": encode_rgb(rgb), "depth": encode_depth(depth), "mask_0": encode_mask(mask)}


def bop_frame(scene_dir: Path, im_id: int, min_px: int, known: set[int]):
    """Returns (request spec, files) of one BOP frame, one target per visible known object."""
    from dclpose.clients.demo import frame_request
    from dclpose.core.bop.scene import BopScene

    scene = BopScene(scene_dir)
    cam = scene.camera(im_id)
    files = {"rgb": encode_rgb(scene.rgb(im_id)), "depth": encode_depth(scene.depth_raw(im_id))}
    targets = []
    for k, gt in enumerate(scene.gt(im_id)):
        m = scene.mask_visib(im_id, k)
        if gt.obj_id in known and m.sum() >= min_px:
            files[f"mask_{k}"] = encode_mask(m)
            targets.append({"object_id": gt.obj_id, "mask": f"mask_{k}"})
    if not targets:
        sys.exit(f"no known object with >= {min_px} visible pixels in {scene_dir} image {im_id}")
    return frame_request(cam, targets, "mm"), files


def multipart(spec: dict, files: dict[str, bytes]) -> dict:
    out = {"request": (None, json.dumps(spec), "application/json")}
    out.update({name: (f"{name}.png", data, "image/png") for name, data in files.items()})
    return out


async def worker(
    client: httpx.AsyncClient, files: dict, stop_at: float, budget: list[int], stats: dict, headers: dict
) -> None:
    while time.perf_counter() < stop_at and budget[0] > 0:
        budget[0] -= 1
        t0 = time.perf_counter()
        try:
            r = await client.post("/v1/pose", files=files, headers=headers)
            status = r.status_code
        except httpx.HTTPError as e:
            status = type(e).__name__
            r = None
        dt = time.perf_counter() - t0
        stats["status"][status] += 1
        if status == 200:
            body = r.json()
            stats["latency"].append(dt)
            stats["targets"] += len(body["results"])
            for k, v in body["timing_ms"].items():
                stats["server"].setdefault(k, []).append(v)
        elif status == 503 and r is not None:
            await asyncio.sleep(min(float(r.headers.get("retry-after", 1)), 1.0))


async def run(args) -> dict:
    headers = {"Authorization": f"Bearer {args.api_key}"} if args.api_key else {}
    limits = httpx.Limits(max_connections=args.clients, max_keepalive_connections=args.clients)
    async with httpx.AsyncClient(base_url=args.url, timeout=30, limits=limits) as client:
        ready = await client.get("/readyz")
        if ready.status_code != 200:
            sys.exit(f"{args.url}/readyz answered {ready.status_code}: {ready.text[:200]}")
        objs = (await client.get("/v1/objects", headers=headers)).json()["objects"]
        usable = [o for o in objs if o["available"]]
        if not usable:
            sys.exit("the service has no usable object")
        if args.bop:
            spec, files = bop_frame(Path(args.bop), args.im, args.min_px, {o["object_id"] for o in usable})
        else:
            obj = next((o for o in usable if o["object_id"] == args.object_id), usable[0])
            spec, files = synthetic_frame(obj["object_id"], obj["diameter_mm"], args.targets)
        form = multipart(spec, files)
        for _ in range(args.warmup):
            r = await client.post("/v1/pose", files=form, headers=headers)
            if r.status_code != 200:
                sys.exit(f"warm-up request failed: {r.status_code} {r.text[:300]}")
        stats = {"status": Counter(), "latency": [], "targets": 0, "server": {}}
        budget = [args.max_requests]
        t0 = time.perf_counter()
        stop_at = t0 + args.duration
        await asyncio.gather(*(worker(client, form, stop_at, budget, stats, headers) for _ in range(args.clients)))
        wall = time.perf_counter() - t0
    lat = np.asarray(stats["latency"]) * 1e3
    ok = len(lat)
    pct = {
        name: (round(float(np.percentile(lat, q)), 2) if ok else None)
        for name, q in (("p50", 50), ("p90", 90), ("p99", 99), ("max", 100))
    }
    return {
        "url": args.url,
        "clients": args.clients,
        "targets_per_request": len(spec["targets"]),
        "wall_s": round(wall, 3),
        "requests_ok": ok,
        "status_counts": {str(k): v for k, v in stats["status"].items()},
        "requests_per_s": round(ok / wall, 3),
        "targets_per_s": round(stats["targets"] / wall, 3),
        "latency_ms": pct,
        "server_timing_ms_mean": {k: round(float(np.mean(v)), 3) for k, v in stats["server"].items()},
    }


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--url", default="http://127.0.0.1:8080")
    p.add_argument("--clients", type=int, default=2)
    p.add_argument("--duration", type=float, default=10.0, help="seconds (at most 600)")
    p.add_argument("--max-requests", type=int, default=1000, help="at most 100000")
    p.add_argument("--warmup", type=int, default=2, help="untimed requests first")
    p.add_argument("--targets", type=int, default=1, help="targets per request (synthetic frame)")
    p.add_argument("--object-id", type=int, help="object of the synthetic frame (default: the first usable)")
    p.add_argument("--bop", help="a BOP scene folder to take the frame from instead")
    p.add_argument("--im", type=int, default=0)
    p.add_argument("--min-px", type=int, default=100)
    p.add_argument("--api-key")
    p.add_argument("--out", help="also write the summary as JSON here")
    args = p.parse_args(argv)
    if not (
        1 <= args.clients <= MAX_CLIENTS
        and 0 < args.duration <= MAX_DURATION_S
        and 1 <= args.max_requests <= MAX_REQUESTS
        and 1 <= args.targets <= 64
    ):
        p.error(
            f"need 1 <= clients <= {MAX_CLIENTS}, 0 < duration <= {MAX_DURATION_S}, "
            f"1 <= max-requests <= {MAX_REQUESTS}, 1 <= targets <= 64"
        )
    check_local(args.url)
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    summary = asyncio.run(run(args))
    print(json.dumps(summary, indent=2))
    if args.out:
        Path(args.out).write_text(json.dumps(summary, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
