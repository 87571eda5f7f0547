"""Slow-loris check: many connections that never finish their request headers, against a real
service process, while a well-behaved client polls ``/readyz`` (docs/API.md, "Slow clients").

Starts ``python -m dclpose.service`` on 127.0.0.1 (the demo model, ``POSE_HEADER_TIMEOUT_S`` as given),
opens ``--connections`` sockets that each send half a request (a request line and one header, never
the blank line), then for ``--watch-s`` seconds polls ``/readyz`` every 100 ms on fresh connections and
records each answer's status and latency, and when the server closed each stuck socket. Bounded:
a fixed number of sockets, every read and request with a timeout, the service stopped at the end.

    .venv/bin/python bench/slow_clients.py --connections 1000 --header-timeout-s 5

Prints one table: the stuck connections closed by the server (and how long after they opened,
against the header timeout), and /readyz's answers while they were held (status counts, p50 / p99 /
max latency in ms).
"""

from __future__ import annotations

import argparse
import os
import selectors
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from dclpose.clients.demo import service_command, stop_process  # noqa: E402


def start_service(port: int, header_timeout_s: float, limit_concurrency: int | None, log: Path):
    env = {
        **os.environ,
        "POSE_HEADER_TIMEOUT_S": str(header_timeout_s),
        "POSE_LOG_FORMAT": "text",
        "POSE_LOG_LEVEL": os.environ.get("POSE_LOG_LEVEL", "INFO"),
    }
    if limit_concurrency is not None:
        env["POSE_LIMIT_CONCURRENCY"] = str(limit_concurrency)
    cmd = service_command(ROOT / "artifacts" / "demo", port, 1)
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log.open("wb"), stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    t0 = time.monotonic()
    while time.monotonic() - t0 < 240:
        if proc.poll() is not None:
            sys.exit(f"the service exited with {proc.returncode}; see {log}")
        try:
            if httpx.get(url + "/readyz", timeout=2).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            pass
        time.sleep(0.3)
    proc.terminate()
    sys.exit("the service did not become ready within 240 s")


def open_stuck(port: int, n: int) -> tuple[list[socket.socket], list[float]]:
    socks, opened = [], []
    for _ in range(n):
        s = socket.create_connection(("127.0.0.1", port), timeout=5)
        s.sendall(b"GET /v1/objects HTTP/1.1\r\nHost: 127.0.0.1\r\n")  # never the blank line
        s.setblocking(False)
        socks.append(s)
        opened.append(time.monotonic())
    return socks, opened


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--connections", type=int, default=1000, help="stuck connections to open (max 5000)")
    ap.add_argument("--header-timeout-s", type=float, default=5.0, help="the service's POSE_HEADER_TIMEOUT_S")
    ap.add_argument("--limit-concurrency", type=int, default=None, help="POSE_LIMIT_CONCURRENCY (default: service's)")
    ap.add_argument("--watch-s", type=float, default=None, help="how long to poll /readyz (default timeout + 5 s)")
    ap.add_argument("--port", type=int, default=18741)
    ap.add_argument("--log", type=Path, default=Path("/tmp/dclpose_slow_clients.log"))
    args = ap.parse_args(argv)
    n = min(max(1, args.connections), 5000)
    watch = args.watch_s if args.watch_s is not None else args.header_timeout_s + 5.0
    proc, url = start_service(args.port, args.header_timeout_s, args.limit_concurrency, args.log)
    try:
        t_open = time.monotonic()
        socks, opened = open_stuck(args.port, n)
        open_s = time.monotonic() - t_open
        sel = selectors.DefaultSelector()
        for i, s in enumerate(socks):
            sel.register(s, selectors.EVENT_READ, i)
        closed_after: dict[int, float] = {}
        answers: list[tuple[int, float]] = []  # (status or 0 for an error, ms)
        next_poll = time.monotonic()
        t_end = time.monotonic() + watch
        with httpx.Client(timeout=5.0) as client:
            while time.monotonic() < t_end and (len(closed_after) < n or time.monotonic() < next_poll + 0.1):
                for key, _ in sel.select(timeout=0.02):
                    i = key.data
                    try:
                        data = key.fileobj.recv(4096)
                    except (BlockingIOError, InterruptedError):
                        continue
                    except OSError:
                        data = b""
                    if not data:  # closed by the server
                        closed_after[i] = time.monotonic() - opened[i]
                        sel.unregister(key.fileobj)
                if time.monotonic() >= next_poll:
                    t0 = time.perf_counter()
                    try:
                        status = client.get(url + "/readyz", headers={"Connection": "close"}).status_code
                    except httpx.HTTPError:
                        status = 0
                    answers.append((status, (time.perf_counter() - t0) * 1e3))
                    next_poll += 0.1
        for s in socks:
            s.close()
    finally:
        stop_process(proc, 20)
    lat = sorted(ms for _, ms in answers)
    statuses: dict[int, int] = {}
    for st, _ in answers:
        statuses[st] = statuses.get(st, 0) + 1
    closed = sorted(closed_after.values())
    q = statistics.quantiles(lat, n=100) if len(lat) >= 2 else lat * 99
    print(
        f"{n} stuck connections opened in {open_s:.2f} s; header timeout {args.header_timeout_s:g} s; "
        f"watched {watch:g} s; service log {args.log}\n"
    )
    print("| measure | value |")
    print("|---|---:|")
    print(f"| stuck connections closed by the server | {len(closed)} of {n} |")
    if closed:
        print(
            f"| closed after (s): min / median / max | {closed[0]:.2f} / {statistics.median(closed):.2f} / "
            f"{closed[-1]:.2f} |"
        )
    print(f"| /readyz polls | {len(answers)} |")
    counts = ", ".join(f"{k or 'error'}: {v}" for k, v in sorted(statuses.items()))
    print(f"| /readyz statuses | {counts} |")
    if lat:
        print(f"| /readyz latency p50 / p99 / max (ms) | {statistics.median(lat):.1f} / {q[98]:.1f} / {lat[-1]:.1f} |")
    return 0 if len(closed) == n else 1


if __name__ == "__main__":
    raise SystemExit(main())
