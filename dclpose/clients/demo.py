"""The main demo: start the service on the bundled demo artefacts and query it with rendered frames.

Usage:
    python -m dclpose.clients.demo                        # what `make demo` runs
    python -m dclpose.clients.demo --url http://127.0.0.1:8080   # query a service that is already running

Renders a few new frames of the demo objects (a scene the model never saw) into data/demo-query
unless they exist, starts `python -m dclpose.service` on 127.0.0.1 (a free port), waits for /readyz,
posts every visible target of each frame, prints each pose with its error against the ground
truth, and stops the service. Rendering needs the `train` extra (pybullet); querying does not.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import httpx
import numpy as np

from dclpose.core.bop.models import read_models_info
from dclpose.core.bop.scene import BopSplit
from dclpose.core.imageio import encode_depth, encode_mask, encode_rgb
from dclpose.core.metrics import add_m, adds_m, rotation_error_deg
from dclpose.core.objects import load_object_models

ROOT = Path(__file__).resolve().parents[2]  # the repository: dclpose/clients/demo.py
DEFAULT_ARTIFACTS = ROOT / "artifacts" / "demo"
DEFAULT_FRAMES = ROOT / "data" / "demo-query"


def render_query_frames(out: Path, n_frames: int, seed: int) -> None:
    """Renders one new scene of the demo objects (needs pybullet) unless it is there already."""
    from dclpose.synth.cli import generate  # the train extra; imported only when frames are missing
    from dclpose.synth.scenes import SceneConfig

    cfg = SceneConfig(frames_per_scene=n_frames, objects_per_scene=(5, 6), distance_m=(0.45, 0.8))
    print(f"rendering {n_frames} query frames into {out} ...", flush=True)
    generate(out, "query", 1, cfg, seed=seed, workers=1, progress=False)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def service_command(artifacts, port: int, threads: int | str, *extra: str) -> list[str]:
    """The command line that serves the artefact folder on 127.0.0.1:``port``, then the ``extra`` flags."""
    return [
        sys.executable,
        "-m",
        "dclpose.service",
        "--model-dir",
        str(artifacts),
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--threads",
        str(threads),
        *extra,
    ]


def stop_process(proc: subprocess.Popen, timeout_s: float) -> None:
    """Terminates ``proc``; kills it (and reaps it) when it has not exited after ``timeout_s``."""
    proc.terminate()
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)


@contextmanager
def running_service(
    artifacts: Path, threads: int, timeout_s: float = 120.0, env: dict | None = None, log: Path | None = None
):
    """Starts the service in a subprocess on 127.0.0.1; yields its URL once /readyz says 200.

    ``env``: extra POSE_* variables (over text logs at WARNING); ``log``: a file for its output."""
    port = free_port()
    cmd = service_command(artifacts, port, threads)
    full_env = {**os.environ, "POSE_LOG_FORMAT": "text", "POSE_LOG_LEVEL": "WARNING", **(env or {})}
    out = None if log is None else Path(log).open("wb")
    proc = subprocess.Popen(cmd, env=full_env, stdout=out, stderr=None if out is None else subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    t0 = time.perf_counter()
    try:
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"the service exited with code {proc.returncode} before it was ready")
            try:
                if httpx.get(f"{url}/readyz", timeout=2.0).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.perf_counter() - t0 > timeout_s:
                raise TimeoutError(f"the service was not ready after {timeout_s:.0f} s")
            time.sleep(0.2)
        print(f"service ready at {url} after {time.perf_counter() - t0:.1f} s (cold start incl. Python start-up)")
        yield url
    finally:
        stop_process(proc, 10)
        if out is not None:
            out.close()


def frame_request(cam, targets: list[dict], t_unit: str) -> dict:
    """The JSON part of a /v1/pose request: a BOP frame of camera ``cam`` (its raw depth image), the
    ``targets`` (``{"object_id", "mask"}`` each), translations answered in ``t_unit``."""
    return {
        "K": cam.K.reshape(-1).tolist(),
        "depth_unit": "scaled",
        "depth_scale_mm": cam.depth_scale_mm,
        "targets": targets,
        "options": {"t_unit": t_unit},
    }


def query_frame(client: httpx.Client, url: str, scene, im_id: int, targets: list) -> dict:
    """Posts one frame with its targets (multipart) and returns the JSON answer."""
    cam = scene.camera(im_id)
    files: dict[str, tuple[str | None, bytes | str, str]] = {
        "rgb": ("rgb.png", encode_rgb(scene.rgb(im_id)), "image/png"),
        "depth": ("depth.png", encode_depth(scene.depth_raw(im_id)), "image/png"),
    }
    request_targets = []
    for t in targets:
        name = f"mask_{t.gt_idx}"
        files[name] = (f"{name}.png", encode_mask(scene.mask_visib(im_id, t.gt_idx)), "image/png")
        request_targets.append({"object_id": t.obj_id, "mask": name})
    files["request"] = (None, json.dumps(frame_request(cam, request_targets, "m")), "application/json")
    r = client.post(f"{url}/v1/pose", files=files, timeout=30.0)
    if r.status_code != 200:
        raise RuntimeError(f"{r.status_code}: {r.text[:500]}")
    return r.json()


def run_queries(url: str, frames: Path, min_visib: float) -> int:
    """Queries every frame of the query split and prints poses with their errors; returns targets done."""
    split = BopSplit(frames, "query")
    objects = load_object_models(frames / "models", 2048)
    infos = read_models_info(frames / "models" / "models_info.json")
    header = (
        f"{'im':>3} {'obj':>3} {'visib':>5} {'conf':>5} {'fit':>5} {'t err mm':>8} {'R err deg':>9} "
        f"{'ADD(-S) mm':>10} {'<0.1d':>5} {'ms':>6}"
    )
    print(header + "\n" + "-" * len(header))
    n_ok, n_all = 0, 0
    with httpx.Client() as client:
        for scene_id in split.scene_ids():
            scene = split.scene(scene_id)
            for im_id in scene.im_ids():
                targets = [
                    t for t in split.targets(scene_ids=[scene_id], min_visib_fract=min_visib) if t.im_id == im_id
                ]
                if not targets:
                    continue
                answer = query_frame(client, url, scene, im_id, targets)
                ms = answer["timing_ms"]["total"]
                for t, res in zip(targets, answer["results"]):
                    gt, info = t.pose, t.info
                    assert gt is not None and info is not None  # the query split has ground truth and gt info
                    obj = objects[t.obj_id]
                    R, t_m = np.asarray(res["R"]), np.asarray(res["t"])
                    err = (
                        adds_m(R, t_m, gt.R, gt.t_m, obj.points_m)
                        if obj.symmetric
                        else add_m(R, t_m, gt.R, gt.t_m, obj.points_m)
                    )
                    ok = err < 0.1 * infos[t.obj_id].diameter_m
                    n_ok += ok
                    n_all += 1
                    print(
                        f"{im_id:>3} {t.obj_id:>3} {info.visib_fract:>5.2f} {res['confidence']:>5.2f} "
                        f"{res['fit_score']:>5.2f} {1000 * np.linalg.norm(t_m - gt.t_m):>8.1f} "
                        f"{float(rotation_error_deg(R, gt.R)):>9.1f} {1000 * err:>10.1f} "
                        f"{'yes' if ok else 'no':>5} {ms:>6.1f}"
                    )
    print(
        f"\n{n_ok} of {n_all} targets within ADD(-S) < 0.1 d; ms = server time for the whole frame; "
        "R err is arbitrary about a continuous symmetry axis (objects 7, 8)"
    )
    return n_all


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dclpose.clients.demo", description=__doc__.split("\n\n")[0])
    ap.add_argument("--artifacts", type=Path, default=DEFAULT_ARTIFACTS, help="exported model folder")
    ap.add_argument("--frames", type=Path, default=DEFAULT_FRAMES, help="BOP folder of query frames (split 'query')")
    ap.add_argument("--n-frames", type=int, default=3, help="frames to render when --frames is empty")
    ap.add_argument("--seed", type=int, default=2026, help="seed of the rendered query scene")
    ap.add_argument("--min-visib", type=float, default=0.3, help="skip targets less visible than this")
    ap.add_argument("--url", default=None, help="query this running service instead of starting one")
    ap.add_argument("--threads", type=int, default=len(os.sched_getaffinity(0)), help="service threads")
    args = ap.parse_args(argv)
    if not (args.frames / "query").is_dir():
        render_query_frames(args.frames, args.n_frames, args.seed)
    if args.url:
        n = run_queries(args.url, args.frames, args.min_visib)
    else:
        if not (args.artifacts / "manifest.json").is_file():
            raise SystemExit(f"no exported model in {args.artifacts}")
        with running_service(args.artifacts, args.threads) as url:
            n = run_queries(url, args.frames, args.min_visib)
    return 0 if n > 0 else 1


if __name__ == "__main__":
    sys.exit(main())
