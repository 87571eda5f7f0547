"""Unit tests of the service's parts: batcher, metrics exposition, settings, logs, inputs, OBJ, fit score."""

import asyncio
import json
import logging
import threading
import time

import numpy as np
import pytest

from dclpose.core.imageio import encode_depth, encode_rgb
from dclpose.core.obj import parse_obj
from dclpose.runtime.frames import sniff
from dclpose.runtime.pipeline import fit_score
from dclpose.service.__main__ import build_settings, parse_args
from dclpose.service.batcher import BatcherStopped, MicroBatcher, QueueFull
from dclpose.service.logs import JsonFormatter, RequestIdFilter, request_id_var
from dclpose.service.metrics import Counter, Histogram, Metrics
from dclpose.service.problems import PoseError
from dclpose.service.settings import Settings, available_cpus


# ----------------------------------------------------------------------------- batcher
def run(coro):
    return asyncio.run(coro)


def test_batcher_groups_concurrent_targets_up_to_max_batch():
    sizes = []

    def run_batch(xs):
        sizes.append(len(xs))
        return [x * 10 for x in xs]

    b = MicroBatcher(run_batch, max_batch=4, max_delay_s=0.2, queue_limit=100)

    async def main():
        return await asyncio.gather(*(b.submit([i]) for i in range(6)))

    out = run(main())
    b.stop()
    assert [o[0].result for o in out] == [0, 10, 20, 30, 40, 50]
    assert sizes == [4, 2] and out[0][0].batch_size == 4
    assert all(o[0].queue_s >= 0 and o[0].inference_s >= 0 for o in out)


def test_batcher_with_two_workers_runs_two_batches_at_once():
    """workers=2 (POSE_INFER_STREAMS 2): a second batch starts while the first runs; every job gets
    its own result and the batch ids stay distinct."""
    both = threading.Barrier(2, timeout=5)  # passes only if two run_batch calls overlap
    b = MicroBatcher(lambda xs: both.wait() is not None and [x + 1 for x in xs], max_batch=1, workers=2)

    async def main():
        return await asyncio.gather(*(b.submit([i]) for i in range(6)))

    out = run(main())
    b.stop()
    assert [o[0].result for o in out] == [1, 2, 3, 4, 5, 6]
    assert len({o[0].batch_id for o in out}) == 6
    with pytest.raises(ValueError, match="workers"):
        MicroBatcher(lambda xs: xs, workers=0)


def test_batcher_without_delay_runs_one_at_a_time():
    sizes = []
    b = MicroBatcher(lambda xs: sizes.append(len(xs)) or xs, max_batch=1, max_delay_s=0.0)

    async def main():
        return await asyncio.gather(*(b.submit([i, i + 100]) for i in range(3)))

    out = run(main())
    b.stop()
    assert sizes == [1] * 6 and [o.result for o in out[2]] == [2, 102]


def test_batcher_does_not_wait_longer_than_the_delay():
    b = MicroBatcher(lambda xs: xs, max_batch=64, max_delay_s=0.05)
    t0 = time.perf_counter()
    (o,) = run(b.submit(["x"]))
    b.stop()
    assert 0.04 <= time.perf_counter() - t0 < 1.0 and o.batch_size == 1


def test_batcher_refuses_a_request_that_overflows_the_queue():
    gate = threading.Event()
    b = MicroBatcher(lambda xs: gate.wait(5) and xs, max_batch=1, queue_limit=2)

    async def main():
        first = asyncio.ensure_future(b.submit(["running"]))
        await asyncio.sleep(0.05)  # the worker holds it; the queue is empty again
        second = asyncio.ensure_future(b.submit(["a", "b"]))
        await asyncio.sleep(0.01)
        with pytest.raises(QueueFull) as err:
            await b.submit(["c"])
        assert err.value.retry_after_s >= 1 and err.value.waiting == 2
        gate.set()
        return await first, await second

    first, second = run(main())
    b.stop()
    assert [o.result for o in second] == ["a", "b"]


def test_batcher_hands_errors_to_every_request_of_the_batch():
    def boom(xs):
        raise ValueError("bad batch")

    b = MicroBatcher(boom, max_batch=2, max_delay_s=0.05)

    async def main():
        return await asyncio.gather(b.submit([1]), b.submit([2]), return_exceptions=True)

    out = run(main())
    assert all(isinstance(e, ValueError) for e in out)
    b.run_batch = lambda xs: xs  # the worker survived the failure
    assert run(b.submit([3]))[0].result == 3
    b.stop()


def test_a_stopped_batcher_refuses_work():
    b = MicroBatcher(lambda xs: xs)
    b.stop()
    with pytest.raises(BatcherStopped):
        run(b.submit([1]))


def test_blocking_submissions_from_threads_share_batches_and_get_their_own_results():
    """submit_blocking (the service's pose path waits there from a pool thread): results in order,
    batches shared between threads like submit's, errors handed to the waiting thread."""
    sizes = []

    def run_batch(xs):
        if "boom" in xs:
            raise ValueError("bad batch")
        sizes.append(len(xs))
        return [x * 2 for x in xs]

    b = MicroBatcher(run_batch, max_batch=4, max_delay_s=0.2)
    out: dict[int, list] = {}
    threads = [
        threading.Thread(target=lambda i=i: out.__setitem__(i, b.submit_blocking([i, i + 10]))) for i in range(2)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(5)
    assert [o.result for o in out[0]] == [0, 20] and [o.result for o in out[1]] == [2, 22]
    assert sizes == [4]  # both threads' targets ran as one batch
    with pytest.raises(ValueError, match="bad batch"):
        b.submit_blocking(["boom"])
    assert b.submit_blocking([]) == []
    b.stop()
    with pytest.raises(BatcherStopped):
        b.submit_blocking([1])


def test_a_blocking_submission_that_times_out_is_not_run():
    gate, ran = threading.Event(), []
    b = MicroBatcher(lambda xs: ran.extend(xs) or gate.wait(5) and xs, max_batch=1)
    holder = threading.Thread(target=b.submit_blocking, args=(["running"],))
    holder.start()
    time.sleep(0.05)  # the worker holds it
    with pytest.raises(TimeoutError):
        b.submit_blocking(["late"], timeout_s=0.05)
    gate.set()
    holder.join(5)
    time.sleep(0.05)
    b.stop()
    assert ran == ["running"]  # the cancelled one was dropped, never run


# ----------------------------------------------------------------------------- metrics
def test_counter_and_histogram_render_the_text_format():
    c = Counter("x_total", "things", ("kind",))
    c.inc(kind='a"b')
    c.inc(2, kind='a"b')
    assert c.render() == ["# HELP x_total things", "# TYPE x_total counter", 'x_total{kind="a\\"b"} 3.0']
    assert c.value(kind='a"b') == 3
    h = Histogram("lat_seconds", "latency", (0.1, 1.0))
    for v in (0.05, 0.5, 5.0):
        h.observe(v)
    lines = h.render()
    assert 'lat_seconds_bucket{le="0.1"} 1.0' in lines and 'lat_seconds_bucket{le="1.0"} 2.0' in lines
    assert 'lat_seconds_bucket{le="+Inf"} 3.0' in lines and "lat_seconds_count 3.0" in lines
    assert "lat_seconds_sum 5.55" in lines and h.count() == 3
    with pytest.raises(ValueError):
        c.inc(other="x")


def test_metrics_render_every_family_once():
    text = Metrics().render()
    for name in ("pose_http_requests_total", "pose_batch_size", "pose_queue_wait_seconds", "pose_errors_total"):
        assert text.count(f"# TYPE {name} ") == 1


def test_each_app_counts_in_its_own_registry():
    a, b = Metrics(), Metrics()  # a second app in the same process registers the same names again
    a.targets.inc(outcome="ok")
    a.queue_depth.set(4)
    assert a.targets.value(outcome="ok") == 1 and b.targets.value(outcome="ok") == 0
    assert "pose_queue_depth 4.0" in a.render() and "pose_queue_depth 0.0" in b.render()
    assert "_created" not in a.render()


# ----------------------------------------------------------------------------- settings, CLI, logs
def test_settings_come_from_the_environment(monkeypatch):
    monkeypatch.setenv("POSE_API_KEYS", "a, b,")
    monkeypatch.setenv("POSE_MAX_BATCH", "8")
    monkeypatch.setenv("POSE_MAX_QUEUE_DELAY_MS", "2.5")
    monkeypatch.setenv("POSE_POSE_VARIANT", "int8")
    s = Settings()
    assert s.api_keys == ["a", "b"] and s.max_batch == 8 and s.max_queue_delay_ms == 2.5
    # the deprecated name still works
    assert s.effective_precision == "int8" and s.runtime_config().session.precision == "int8"
    assert Settings(threads=0).intra_op_threads == available_cpus() and Settings(threads=3).intra_op_threads == 3
    assert s.icp == "on"  # the lead picks the default after measuring (docs/API.md)
    monkeypatch.setenv("POSE_ICP", "off")
    from dclpose.service.loader import engine_config

    assert Settings().icp == "off" and engine_config(Settings()).icp.mode == "off"
    monkeypatch.setenv("POSE_ICP", "sometimes")
    with pytest.raises(ValueError):
        Settings()
    monkeypatch.delenv("POSE_ICP")
    # the rotation search: defaults, then each knob from the environment into the engine's policy
    h = engine_config(Settings()).hypotheses
    assert (h.mode, h.min_fit, h.seeds, h.seen.top_k, h.unseen.top_k) == ("auto", 0.95, 144, 48, 48)
    assert (h.seen.final_k, h.unseen.final_k) == (2, 4)
    assert (h.min_fit_refined, h.min_turn_deg) == (0.85, 3.0)
    monkeypatch.setenv("POSE_HYPOTHESES", "always")
    monkeypatch.setenv("POSE_HYPOTHESIS_FIT", "0.9")
    monkeypatch.setenv("POSE_HYPOTHESIS_REFINE", "8")
    monkeypatch.setenv("POSE_HYPOTHESIS_FIT_REFINED", "0.8")
    monkeypatch.setenv("POSE_HYPOTHESIS_TURN_DEG", "10")
    h = engine_config(Settings()).hypotheses
    assert (h.mode, h.min_fit, h.seen.top_k, h.unseen.top_k) == ("always", 0.9, 8, 8)
    assert (h.seen.final_k, h.unseen.final_k, h.seen.coarse_points) == (2, 4, 64)
    assert (h.min_fit_refined, h.min_turn_deg) == (0.8, 10.0)
    for name, bad in (
        ("POSE_HYPOTHESES", "sometimes"),
        ("POSE_HYPOTHESIS_FIT", "1.5"),
        ("POSE_HYPOTHESIS_FIT_REFINED", "-0.1"),
        ("POSE_HYPOTHESIS_TURN_DEG", "200"),
        ("POSE_HYPOTHESIS_REFINE", "0"),
        ("POSE_HYPOTHESIS_REFINE", "144"),
    ):
        monkeypatch.setenv(name, bad)
        with pytest.raises(ValueError):
            Settings()
        monkeypatch.delenv(name)
    monkeypatch.setenv("POSE_MAX_BATCH", "0")
    with pytest.raises(ValueError):
        Settings()


def test_cli_flags_override_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("POSE_THREADS", "2")
    monkeypatch.setenv("POSE_LOG_FORMAT", "text")
    from dclpose.service.settings import get_settings

    get_settings.cache_clear()
    try:
        args = parse_args(["--model-dir", str(tmp_path), "--threads", "1", "--port", "9000"])
        s = build_settings(args)
    finally:
        get_settings.cache_clear()
    assert s.model_dir == tmp_path and s.threads == 1 and s.log_format == "text" and args.port == 9000


def test_json_logs_carry_the_request_id():
    rec = logging.LogRecord("service", logging.INFO, __file__, 1, "hello %s", ("x",), None)
    rec.duration_ms = 1.5
    token = request_id_var.set("rid-7")
    try:
        RequestIdFilter().filter(rec)
    finally:
        request_id_var.reset(token)
    out = json.loads(JsonFormatter().format(rec))
    assert out["msg"] == "hello x" and out["request_id"] == "rid-7" and out["duration_ms"] == 1.5


# ----------------------------------------------------------------------------- inputs, OBJ, fit
def test_sniff_reads_png_and_jpeg_headers_without_decoding():
    png16 = sniff(encode_depth(np.zeros((5, 7), np.uint16)), "d")
    assert (png16.format, png16.width, png16.height, png16.bit_depth, png16.colour_type) == ("png", 7, 5, 16, 0)
    jpg = sniff(encode_rgb(np.zeros((9, 11, 3), np.uint8), ".jpg"), "rgb")
    assert (jpg.format, jpg.width, jpg.height, jpg.bit_depth) == ("jpeg", 11, 9, 8)
    for bad in (b"", b"GIF89a....", b"\x89PNG\r\n\x1a\n\0\0"):
        with pytest.raises(PoseError) as err:
            sniff(bad, "rgb")
        assert err.value.kind == "corrupt_image"


def test_obj_parser_reads_polygons_colours_and_negative_indices():
    m = parse_obj("# quad\nv 0 0 0 1 0 0\nv 1 0 0 0 1 0\nv 1 1 0 0 0 1\nv 0 1 0 1 1 1\nvt 0 0\nf -4/1 -3 -2 -1\n")
    assert m.faces.tolist() == [[0, 1, 2], [0, 2, 3]] and m.colors[0].tolist() == [255, 0, 0]
    for text in ("v 0 0\n", "v 0 0 0\nf 1 2 3\n", "f 1 2 3\n", "v 0 0 0\nf 0 0 0\n", "v a b c\n"):
        with pytest.raises(ValueError):
            parse_obj(text)


def test_fit_score_counts_points_within_the_threshold():
    model = np.array([[0, 0, 0], [0.01, 0, 0]], np.float64)
    obs = np.array([[0, 0, 1.0], [0.0, 0, 1.004], [0.0, 0, 1.02]])
    assert fit_score(obs, model, np.eye(3), np.array([0, 0, 1.0]), 0.005) == pytest.approx(2 / 3)


def test_the_user_doc_lists_every_problem_code():
    from pathlib import Path

    from dclpose.service.problems import PROBLEMS

    doc = (Path(__file__).resolve().parents[1] / "docs" / "API.md").read_text()
    missing = [k for k in PROBLEMS if f"| `{k}` |" not in doc]
    assert not missing, missing


def test_session_options_spinning_follows_the_setting():
    from dclpose.runtime.network import session_options
    from dclpose.service.settings import Settings

    assert Settings().ort_spinning is False  # the default measured best on 2 cores (docs/BENCHMARKS.md)
    for spin, value in ((True, "1"), (False, "0")):
        opts = session_options(2, spin)
        assert opts.get_session_config_entry("session.intra_op.allow_spinning") == value
        assert opts.intra_op_num_threads == 2 and opts.inter_op_num_threads == 1


def test_a_flood_of_one_error_is_rate_limited_and_counted():
    from dclpose.service.logs import RateLimitFilter

    now = [0.0]
    f = RateLimitFilter(burst=5, window_s=10.0, clock=lambda: now[0])

    def rec(msg, level=logging.ERROR, name="uvicorn.error"):
        return logging.LogRecord(name, level, __file__, 1, msg, (), None)

    flood = [f.filter(rec("Exception in ASGI application: [Errno 24] Too many open files")) for _ in range(10_000)]
    assert sum(flood) == 5  # the burst, then nothing for this window
    assert f.filter(rec("another error"))  # other kinds are counted apart
    assert all(f.filter(rec("GET /v1/pose 200", logging.INFO, "dclpose.service.access")) for _ in range(100))
    now[0] = 10.0  # next window: the first one through says how many were dropped
    r = rec("Exception in ASGI application: [Errno 24] Too many open files")
    assert f.filter(r) and r.suppressed == 9_995 and "9995 more like this suppressed" in r.getMessage()


def test_icp_models_are_built_after_the_engine_is_up(tmp_path, monkeypatch):
    """The ICP models (most of the cold start) are built in the background: the Engine is usable at
    once, and a request that needs one still gets it (built once, under the catalogue's lock)."""
    import threading
    import time

    from test_service_support import fake_engine

    from dclpose.runtime.catalog import CatalogEntry

    release = threading.Event()
    built = []

    def slow_build(self):
        release.wait(10)  # the background build holds on until the test lets it go
        built.append(self.obj_id)
        return None

    monkeypatch.setattr(CatalogEntry, "_build_icp", slow_build)
    t0 = time.perf_counter()
    engine = fake_engine(tmp_path)
    assert time.perf_counter() - t0 < 5 and engine.icp_build_s is None  # not waiting for the models
    assert not engine.wait_icp_warm(0.05)
    release.set()
    assert engine.wait_icp_warm(10) and engine.icp_build_s is not None
    assert sorted(built) == sorted(e.obj_id for e in engine.catalog.entries() if e.available)
