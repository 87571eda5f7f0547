"""Is one small pose graph cheaper on all the cores, or two calls side by side on one core each?

The pose graph alone (the artefact folder's, the service's backend and precision by default; random inputs
of the manifest's sizes, batch 1): the latency of a lone call on 1 and on all threads, then the
calls per second that ``callers`` threads calling at once get with ``POSE_INFER_STREAMS`` 1 (one
stream of every thread: the calls take turns) and 2 (overlapping calls on a second compiled model,
two streams of one thread each). Prints one table; run it on a quiet machine.

Usage:
    python bench/infer_streams.py --artifacts artifacts/demo [--backend openvino --precision bf16] \\
        [--threads 2] [--seconds 5]
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dclpose.core.artifacts import read_manifest  # noqa: E402
from dclpose.runtime.loading import pose_file_key  # noqa: E402
from dclpose.runtime.sessions import SessionConfig, cpu_summary, open_graph  # noqa: E402


def inputs(m, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    pts = lambda n: (rng.normal(size=(1, n, 3)) * 0.3).astype(np.float32)  # noqa: E731
    return {
        "points_obs": pts(m.n_obs),
        "colors_obs": rng.random((1, m.n_obs, 3), dtype=np.float32),
        "model_features": rng.normal(size=(1, m.n_model, m.model_feature_dim)).astype(np.float32),
        "points_model": pts(m.n_model),
    }


def lone_ms(graph, feeds, reps: int) -> float:
    for _ in range(5):
        graph.run(["R"], feeds)
    t = []
    for _ in range(reps):
        t0 = time.perf_counter()
        graph.run(["R"], feeds)
        t.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(t))


def calls_per_s(graph, feeds, callers: int, seconds: float) -> tuple[float, float]:
    """(calls/s, CPU seconds per call) with ``callers`` threads calling for ``seconds``."""
    stop = time.perf_counter() + seconds
    counts = [0] * callers
    go = threading.Barrier(callers + 1)

    def work(i):
        go.wait()
        while time.perf_counter() < stop:
            graph.run(["R"], feeds)
            counts[i] += 1

    threads = [threading.Thread(target=work, args=(i,)) for i in range(callers)]
    for t in threads:
        t.start()
    c0, t0 = time.process_time(), time.perf_counter()
    go.wait()
    for t in threads:
        t.join()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    n = sum(counts)
    return n / wall, cpu / max(n, 1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--artifacts", type=Path, default=Path("artifacts/demo"))
    ap.add_argument("--backend", default="auto", help="auto (the service's default), onnxruntime or openvino")
    ap.add_argument("--precision", default="auto", help="auto (the service's default), fp32, bf16 or int8")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--callers", type=int, default=2)
    ap.add_argument("--reps", type=int, default=50)
    ap.add_argument("--seconds", type=float, default=5.0)
    args = ap.parse_args(argv)
    resolved = SessionConfig(backend=args.backend, precision=args.precision).resolved()  # what auto is here
    args.backend, args.precision = resolved.backend, resolved.precision
    m = read_manifest(args.artifacts)
    path = m.path(m.pose_files[pose_file_key(args.precision)])
    feeds = inputs(m)

    def graph(threads: int, streams: int):
        g = open_graph(path, SessionConfig(threads, backend=args.backend, precision=args.precision, streams=streams))
        return g, {k: feeds[k] for k in g.input_names}

    print(f"{path.name} on {args.backend}/{args.precision}, batch 1, {args.threads} threads; {cpu_summary()}")
    print(f"| configuration | lone call p50 (ms) | calls/s, {args.callers} callers | CPU ms per call |")
    print("|---|---:|---:|---:|")
    g1, f1 = graph(1, 1)
    print(f"| 1 thread | {lone_ms(g1, f1, args.reps):.2f} | - | - |")
    for streams in (1, 2):
        g, f = graph(args.threads, streams)
        lone = lone_ms(g, f, args.reps)
        rate, cpu = calls_per_s(g, f, args.callers, args.seconds)
        shared = getattr(g, "calls_shared", 0)
        print(
            f"| {args.threads} threads, POSE_INFER_STREAMS {streams} | {lone:.2f} | {rate:.1f} | {1e3 * cpu:.2f} |"
            + (f" ({shared} overlapping calls)" if streams > 1 else "")
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
