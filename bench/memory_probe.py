"""Peak RSS of a real service process under large pose requests (docs/API.md, "Memory").

Starts ``python -m dclpose.service`` on 127.0.0.1 (the demo model), posts each scenario ``--concurrency``
at once for ``--rounds`` rounds (a bounded loop, every request with a timeout) and prints the server's
RSS before, its peak (VmHWM) and its RSS after each scenario, read from /proc/<pid>/status.

    .venv/bin/python bench/memory_probe.py --concurrency 4 --rounds 3
    .venv/bin/python bench/memory_probe.py --code-root /tmp/head   # another checkout's service/dclpose.core

Scenarios (all images all-zero unless said):
  issue     4096 x 4096 rgb + 16-bit depth + 64 masks of 4096 x 4096 (1.1 MB of PNG, 1.1 GB decoded)
  largest   4096 x 3072 rgb + depth + 5 masks: the most the default POSE_MAX_DECODED_MB (128) lets in
  object    4096 x 3072, one 1000 x 1000 object at 0.5 m: decoded, preprocessed, posed (200)
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from dclpose.clients.demo import service_command, stop_process  # noqa: E402
from dclpose.core.imageio import encode_depth, encode_mask, encode_rgb  # noqa: E402

K = [600.0, 0, 2048.0, 0, 600.0, 1536.0, 0, 0, 1]


def status_kib(pid: int) -> dict[str, int]:
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        k, _, v = line.partition(":")
        if k in ("VmRSS", "VmHWM"):
            out[k] = int(v.split()[0])
    return out


def reset_hwm(pid: int) -> bool:
    """Resets VmHWM to the current RSS (Linux >= 4.0: write 5 to clear_refs); False if not allowed."""
    try:
        Path(f"/proc/{pid}/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def scenario(name: str):
    if name == "issue":
        w, h, n_masks = 4096, 4096, 64
    elif name == "largest":
        w, h, n_masks = 4096, 3072, 5
    else:
        w, h, n_masks = 4096, 3072, 1
    rgb = np.zeros((h, w, 3), np.uint8)
    depth = np.zeros((h, w), np.uint16)
    mask = np.zeros((h, w), bool)
    if name == "object":
        depth[1000:2000, 1500:2500] = 500
        mask[1000:2000, 1500:2500] = True
        rgb[1000:2000, 1500:2500] = 128
    files = {"rgb": ("rgb.png", encode_rgb(rgb), "image/png"), "depth": ("depth.png", encode_depth(depth), "image/png")}
    m = encode_mask(mask)
    for i in range(n_masks):
        files[f"mask_{i}"] = (f"mask_{i}.png", m, "image/png")
    req = {
        "K": K,
        "depth_unit": "scaled",
        "depth_scale_mm": 1.0,
        "targets": [{"object_id": 1, "mask": f"mask_{i}"} for i in range(n_masks)],
    }
    files["request"] = (None, json.dumps(req), "application/json")
    return files, sum(len(v[1]) for k, v in files.items() if k != "request")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dir", default=str(ROOT / "artifacts" / "demo"))
    ap.add_argument("--code-root", default=str(ROOT), help="folder holding the service/ and dclpose/core/ to run")
    ap.add_argument("--port", type=int, default=18731)
    ap.add_argument("--concurrency", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--scenarios", default="issue,largest,object")
    ap.add_argument("--timeout-s", type=float, default=120.0, help="per request")
    ap.add_argument("--env", action="append", default=[], help="KEY=VALUE for the server (repeatable)")
    args = ap.parse_args()
    env = dict(os.environ, PYTHONPATH=args.code_root, POSE_LOG_LEVEL="WARNING", POSE_ICP="off")
    env.update(kv.split("=", 1) for kv in args.env)
    proc = subprocess.Popen(
        service_command(args.model_dir, args.port, 1),
        cwd=args.code_root,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    url = f"http://127.0.0.1:{args.port}"
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            try:
                if httpx.get(url + "/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if proc.poll() is not None:
                print("the server exited", proc.returncode)
                return 1
            time.sleep(0.5)
        else:
            print("the server did not become ready")
            return 1
        print(f"code {args.code_root}, {args.concurrency} concurrent x {args.rounds} rounds, env {args.env}")
        print(f"{'scenario':<8} {'upload MB':>9} {'statuses':<28} {'RSS before':>10} {'peak':>8} {'after':>8}  MiB")
        for name in args.scenarios.split(","):
            files, nbytes = scenario(name)
            time.sleep(1.0)
            reset_hwm(proc.pid)
            before = status_kib(proc.pid)
            codes: dict[str, int] = {}

            def post(_, files=files):
                try:
                    r = httpx.post(url + "/v1/pose", files=files, timeout=args.timeout_s)
                except httpx.HTTPError as e:
                    return f"--- {type(e).__name__}"
                code = r.json().get("code", "ok") if r.status_code != 200 else "ok"
                return f"{r.status_code} {code}"

            with cf.ThreadPoolExecutor(args.concurrency) as ex:
                for _ in range(args.rounds):
                    for c in ex.map(post, range(args.concurrency)):
                        codes[c] = codes.get(c, 0) + 1
            time.sleep(1.0)
            after = status_kib(proc.pid)
            st = ", ".join(f"{n}x {c}" for c, n in sorted(codes.items()))
            print(
                f"{name:<8} {nbytes / 1e6:9.2f} {st:<28} {before['VmRSS'] / 1024:10.0f} "
                f"{after['VmHWM'] / 1024:8.0f} {after['VmRSS'] / 1024:8.0f}",
                flush=True,
            )
    finally:
        stop_process(proc, 10)
    return 0


if __name__ == "__main__":
    sys.exit(main())
