"""Where one pose request's time goes inside the service process: every stage timed alone, then the
whole app in-process, so the difference is the framework (routing, middleware, thread hops).

Usage:
    python bench/request_path.py --artifacts artifacts/demo --bop data/demo/test/000000 --repeats 200
    python bench/request_path.py ... --json runs/request_path.json

The requests are the ones ``bench/load_test.py --per-target`` sends (one target each, built by the
Python client: cut to the target's box + 16 px, raw uint16 depth), round robin over the frame's
objects. Each stage runs the service's own function on them, one after the other in this thread:

- ``body``: Starlette's multipart parser (what the route's ``request.form()`` runs) on the body;
- ``spec``: ``parse_spec`` (the JSON part through the API's pydantic model);
- ``decode``: ``PoseRuntime.frame_memory`` + ``decode`` (images sniffed, then decoded);
- ``prepare``: ``prepare_all`` (crop -> back-projected, sampled, normalised cloud + warnings);
- ``graph``: ``run`` (the pose graph, batch 1);
- ``icp`` / ``fit`` / ``finish``: ``finish_all`` (de-normalisation, ICP, fit score, warnings),
  with the ICP and the fit score also timed alone;
- ``response``: the answer through ``PoseResponse`` and to JSON bytes, as FastAPI does for the route's
  ``response_model``;

then ``app``: the same requests through the whole ASGI app (``create_app``: middleware, routing,
admission, the route, the thread pool and the micro-batcher), called in-process (no socket, no
uvicorn HTTP parsing). It prints the median wall time of each and the calling thread's CPU time
(``time.thread_time``: waiting for a core does not count, so it holds up better than wall time on a
shared machine; the graph's own threads are not in it). Say what else ran.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def requests_of(scene_dir: Path, im_id: int, known: set[int], min_px: int = 100) -> list[tuple[str, bytes]]:
    """Returns (content type, body) of one multipart request per visible known object of one frame."""
    import httpx

    from bench.load_test import bop_targets
    from dclpose.clients.client import PoseTarget, build_pose_request

    rgb, depth, cam, targets = bop_targets(scene_dir, im_id, min_px, known)
    out = []
    for obj, m in targets:
        files = build_pose_request(
            rgb, depth, cam.K, [PoseTarget(obj, m)], depth_scale_mm=cam.depth_scale_mm, t_unit="mm"
        )
        req = httpx.Request("POST", "http://127.0.0.1/v1/pose", files=files)
        out.append((req.headers["content-type"], req.read()))
    return out


def _scope(ctype: str, body: bytes) -> dict:
    headers = [
        (b"host", b"127.0.0.1"),
        (b"content-type", ctype.encode()),
        (b"content-length", str(len(body)).encode()),
    ]
    return {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": "POST",
        "scheme": "http",
        "path": "/v1/pose",
        "raw_path": b"/v1/pose",
        "root_path": "",
        "query_string": b"",
        "headers": headers,
        "client": ("127.0.0.1", 5000),
        "server": ("127.0.0.1", 8080),
    }


async def call_app(app, ctype: str, body: bytes) -> tuple[int, bytes]:
    """Runs one request through the ASGI app; returns (status, response body)."""
    sent = False
    status, chunks = 0, []

    async def receive():
        nonlocal sent
        if sent:
            await asyncio.sleep(3600)  # the route never waits for a disconnect while it answers
            return {"type": "http.disconnect"}
        sent = True
        return {"type": "http.request", "body": body, "more_body": False}

    async def send(msg):
        nonlocal status
        if msg["type"] == "http.response.start":
            status = msg["status"]
        elif msg["type"] == "http.response.body":
            chunks.append(msg.get("body", b""))

    await app(_scope(ctype, body), receive, send)
    return status, b"".join(chunks)


async def read_form(ctype: str, body: bytes):
    from starlette.requests import Request

    async def receive():
        return {"type": "http.request", "body": body, "more_body": False}

    headers = [(b"content-type", ctype.encode()), (b"content-length", str(len(body)).encode())]
    form = await Request({"type": "http", "method": "POST", "headers": headers}, receive).form(
        max_part_size=4 * 1024 * 1024
    )
    parts = {}
    for name, v in form.multi_items():
        parts[name] = v if isinstance(v, str) else await v.read()
    await form.close()
    return parts


class Timer:
    """Collects wall and thread-CPU seconds per stage."""

    def __init__(self):
        self.wall: dict[str, list[float]] = {}
        self.cpu: dict[str, list[float]] = {}

    def time(self, name: str, fn, *args):
        w0, c0 = time.perf_counter(), time.thread_time()
        out = fn(*args)
        self.cpu.setdefault(name, []).append(time.thread_time() - c0)
        self.wall.setdefault(name, []).append(time.perf_counter() - w0)
        return out

    def add(self, name: str, wall: float, cpu: float) -> None:
        self.wall.setdefault(name, []).append(wall)
        self.cpu.setdefault(name, []).append(cpu)

    def medians(self) -> dict[str, dict[str, float]]:
        return {
            k: {"wall_ms": 1e3 * float(np.median(self.wall[k])), "cpu_ms": 1e3 * float(np.median(self.cpu[k]))}
            for k in self.wall
        }


def _decode(runtime, spec, parts: dict, masks: dict):
    runtime.frame_memory(spec, parts["rgb"], parts["depth"], masks)
    return runtime.decode(spec, parts["rgb"], parts["depth"], masks)


def _respond(adapter, body: dict) -> bytes:
    v = adapter.validate_python(body)
    return json.dumps(adapter.dump_python(v, mode="json"), separators=(",", ":")).encode()


def stages(args, reqs: list[tuple[str, bytes]]) -> dict:
    """Times every stage alone (in this thread) over --repeats requests, round robin."""
    from pydantic import TypeAdapter

    from dclpose.api.models import PoseResponse
    from dclpose.core.preprocess import denormalise_translation
    from dclpose.runtime.estimator import PoseRuntime
    from dclpose.runtime.frames import parse_spec
    from dclpose.runtime.loading import open_model
    from dclpose.runtime.pipeline import fit_score, refine_target
    from dclpose.service.settings import Settings

    rc = Settings(model_dir=args.artifacts).runtime_config()
    opened = open_model(args.artifacts, rc, None, None, None)
    runtime = PoseRuntime(opened.network, opened.catalog, rc)
    runtime.network.warm_up((1,))
    runtime.warm_icp()

    response = TypeAdapter(PoseResponse)
    loop = asyncio.new_event_loop()
    t = Timer()
    for k in range(args.repeats + 5):
        ctype, body = reqs[k % len(reqs)]
        w0, c0 = time.perf_counter(), time.thread_time()
        parts = loop.run_until_complete(read_form(ctype, body))
        wall, cpu = time.perf_counter() - w0, time.thread_time() - c0
        spec = t.time("spec", parse_spec, parts["request"])
        masks = {n: parts[n] for n in {tt.mask for tt in spec.targets}}

        frame = t.time("decode", _decode, runtime, spec, parts, masks)
        prepared = t.time("prepare", runtime.prepare_all, frame)
        outs = t.time("graph", runtime.run, prepared)
        p, o = prepared[0], outs[0]
        R = np.asarray(o["R"], np.float64).reshape(3, 3)
        t_m = denormalise_translation(np.asarray(o["t_norm"], np.float64).reshape(3), p.cloud.centre_m, p.cloud.scale_m)
        t.time("icp", refine_target, p, R, t_m, rc.icp)
        f = p.entry.require_features()
        t.time("fit", fit_score, p.cloud.points_cam_m, f.points_m, R, t_m, p.entry.fit_threshold_m())
        results = t.time("finish", runtime.finish_all, frame, prepared, dict(enumerate(outs)))
        body_out = {"request_id": "x" * 32, "model_version": runtime.model_version, "results": results}
        body_out["timing_ms"] = dict.fromkeys(
            ("decode", "preprocess", "queue", "inference", "postprocess", "total"), 1.0
        )

        t.time("response", _respond, response, body_out)
        if k >= 5:
            t.add("body", wall, cpu)
        else:  # warm-up rounds: forget them
            t.wall, t.cpu = {}, {}
    loop.close()
    return t.medians()


def whole_app(args, reqs: list[tuple[str, bytes]]) -> dict:
    """Times the same requests through the whole ASGI app, in-process."""
    from dclpose.service.main import create_app
    from dclpose.service.settings import Settings

    app = create_app(Settings(model_dir=args.artifacts))

    async def go():
        async with app.router.lifespan_context(app):
            while app.state.engine is None:
                if app.state.load_error is not None:
                    raise SystemExit(f"the model did not load: {app.state.load_error}")
                await asyncio.sleep(0.05)
            app.state.engine.wait_icp_warm(60)
            walls, cpus, server = [], [], []
            for k in range(args.repeats + 5):
                ctype, body = reqs[k % len(reqs)]
                w0, c0 = time.perf_counter(), time.thread_time()
                status, out = await call_app(app, ctype, body)
                wall, cpu = time.perf_counter() - w0, time.thread_time() - c0
                if status != 200:
                    raise SystemExit(f"the app answered {status}: {out[:300]!r}")
                if k >= 5:
                    walls.append(wall)
                    cpus.append(cpu)
                    server.append(json.loads(out)["timing_ms"])
            return {
                "wall_ms": 1e3 * float(np.median(walls)),
                "cpu_ms": 1e3 * float(np.median(cpus)),
                "route_total_ms": float(np.median([t["total"] for t in server])),
                "route_timing_ms": {k: float(np.median([t[k] for t in server])) for k in server[0]},
            }

    return asyncio.run(go())


ORDER = ("body", "spec", "decode", "prepare", "graph", "icp", "fit", "finish", "response")


def table(res: dict) -> str:
    s, a = res["stages"], res["app"]
    lines = [
        "| stage | wall p50 (ms) | this thread's CPU p50 (ms) |",
        "|---|---:|---:|",
    ]
    for k in ORDER:
        note = " (of which the two above)" if k == "finish" else ""
        lines.append(f"| {k}{note} | {s[k]['wall_ms']:.3f} | {s[k]['cpu_ms']:.3f} |")
    alone = sum(s[k]["wall_ms"] for k in ORDER if k not in ("icp", "fit"))
    lines.append(f"| **sum of the stages** (icp, fit inside finish) | **{alone:.3f}** | |")
    lines.append(f"| **the whole app, in-process** | **{a['wall_ms']:.3f}** | {a['cpu_ms']:.3f} (event loop thread) |")
    lines.append(f"| the route's own `timing_ms.total` | {a['route_total_ms']:.3f} | |")
    lines.append(f"| framework and thread hops (app - sum) | {a['wall_ms'] - alone:.3f} | |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--artifacts", type=Path, default=ROOT / "artifacts" / "demo")
    ap.add_argument("--bop", type=Path, default=ROOT / "data" / "demo" / "test" / "000000", help="BOP scene folder")
    ap.add_argument("--im", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if not (args.bop / "scene_gt.json").is_file():
        ap.error(f"{args.bop} is not a BOP scene folder (make data renders data/demo/test)")
    if not 1 <= args.repeats <= 100_000:
        ap.error("--repeats must be in 1..100000")
    from dclpose.core.bop.models import read_models_info
    from dclpose.runtime.sessions import cpu_summary

    info = read_models_info(args.artifacts / "models" / "models_info.json")
    reqs = requests_of(args.bop, args.im, set(info))
    t0 = time.time()
    res = {
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": f"{platform.node()} ({cpu_summary()}, {platform.machine()}, Python {platform.python_version()})",
        "load_average_before": os.getloadavg(),
        "requests": len(reqs),
        "repeats": args.repeats,
        "stages": stages(args, reqs),
        "app": whole_app(args, reqs),
    }
    res["seconds"] = time.time() - t0
    res["load_average_after"] = os.getloadavg()
    la0, la1 = res["load_average_before"][0], res["load_average_after"][0]
    print(f"{res['date']}, {res['machine']}, load average {la0:.2f} -> {la1:.2f}")
    print(table(res))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
