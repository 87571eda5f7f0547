"""The Python client's own CPU per pose call, against a service on this machine.

Usage:
    python bench/client_cpu.py --url http://127.0.0.1:8080                 # this checkout's client
    python bench/client_cpu.py --url http://127.0.0.1:8080 --checkout /tmp/base   # another checkout's

Times, in this thread (``time.thread_time``: waiting for the service does not count, so the figure
holds up on a shared machine), --calls calls each of:

- ``PoseClient.pose``: cropping, encoding and sending one target of a BOP frame, reading the answer;
- httpx POST of the same request prebuilt, as ``files=`` (httpx encodes the multipart each call)
  and as one ``content=`` (the body encoded once);
- httpx GET /livez: the client's fixed cost per call.

``--checkout`` puts another checkout's ``dclpose`` first on the path (its client, its defaults),
so two clients can be compared against the same service; alternate the runs. Bounded: at most 1000
calls each; the service must listen on 127.0.0.1.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def cpu_ms(fn, calls: int) -> float:
    """Median thread CPU of fn() over calls calls, after 5 untimed ones, in ms."""
    for _ in range(5):
        fn()
    out = []
    for _ in range(calls):
        c0 = time.thread_time()
        fn()
        out.append(time.thread_time() - c0)
    return 1e3 * float(np.median(out))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--url", required=True)
    ap.add_argument("--bop", type=Path, default=ROOT / "data" / "demo" / "test" / "000000")
    ap.add_argument("--im", type=int, default=0)
    ap.add_argument("--calls", type=int, default=80)
    ap.add_argument("--checkout", type=Path, help="another checkout whose client to time")
    args = ap.parse_args(argv)
    if not 1 <= args.calls <= 1000:
        ap.error("--calls must be in 1..1000")
    sys.path.insert(0, str(args.checkout or ROOT))
    sys.path.insert(1, str((args.checkout or ROOT) / "bench"))  # its load_test, matching its client
    import httpx
    from load_test import bop_targets, check_local

    import dclpose.clients.client as C

    check_local(args.url)
    rgb, depth, cam, targets = bop_targets(args.bop, args.im, 100, set(range(1, 10_000)))
    target = [C.PoseTarget(*targets[0])]
    kw = dict(depth_scale_mm=cam.depth_scale_mm, t_unit="mm")
    files = C.build_pose_request(rgb, depth, cam.K, target, **kw)
    req = httpx.Request("POST", f"{args.url}/v1/pose", files=files)
    body, ctype = req.read(), req.headers["content-type"]
    rows = []
    with C.PoseClient(args.url) as pc, httpx.Client(base_url=args.url, timeout=30.0) as hc:
        rows.append(
            (
                "PoseClient.pose (crop, encode, send, read)",
                cpu_ms(lambda: pc.pose(rgb, depth, cam.K, target, **kw), args.calls),
            )
        )
        rows.append(
            (
                "httpx POST, files= (encoded each call)",
                cpu_ms(lambda: hc.post("/v1/pose", files=files).json(), args.calls),
            )
        )
        rows.append(
            (
                "httpx POST, content= (encoded once)",
                cpu_ms(lambda: hc.post("/v1/pose", content=body, headers={"content-type": ctype}).json(), args.calls),
            )
        )
        rows.append(("httpx GET /livez", cpu_ms(lambda: hc.get("/livez").status_code, args.calls)))
    print(f"client {C.__file__}; {args.calls} calls each; median CPU of this thread per call\n")
    print("| call | client CPU (ms) |\n|---|---:|")
    for name, ms in rows:
        print(f"| {name} | {ms:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
