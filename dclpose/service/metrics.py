"""A small Prometheus registry (counters, gauges, histograms) and its text exposition (0.0.4).

Hand-written because prometheus_client is not in the serving image; thread-safe (the batcher's
worker thread observes batch sizes while the event loop counts requests).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"

LATENCY_BUCKETS_S = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256)


def _escape(value: str) -> str:
    return str(value).replace("\\", r"\\").replace("\n", r"\n").replace('"', r"\"")


def _labels(names: Sequence[str], values: Sequence[str], extra: str = "") -> str:
    parts = [f'{n}="{_escape(v)}"' for n, v in zip(names, values)]
    if extra:
        parts.append(extra)
    return "{" + ",".join(parts) + "}" if parts else ""


def _num(x: float) -> str:
    if math.isinf(x):
        return "+Inf" if x > 0 else "-Inf"
    x = float(x)
    return str(int(x)) if x.is_integer() and abs(x) < 1e15 else repr(x)


class _Metric:
    kind = ""

    def __init__(self, name: str, help_text: str, labelnames: Sequence[str] = ()):
        self.name, self.help, self.labelnames = name, help_text, tuple(labelnames)
        self._lock = threading.Lock()
        self._values: dict[tuple[str, ...], object] = {}

    def _key(self, labels: dict[str, str]) -> tuple[str, ...]:
        if set(labels) != set(self.labelnames):
            raise ValueError(f"{self.name} takes labels {self.labelnames}, got {sorted(labels)}")
        return tuple(str(labels[n]) for n in self.labelnames)

    def header(self) -> list[str]:
        return [f"# HELP {self.name} {self.help}", f"# TYPE {self.name} {self.kind}"]


class Counter(_Metric):
    kind = "counter"

    def inc(self, amount: float = 1.0, **labels: str) -> None:
        key = self._key(labels)
        with self._lock:
            self._values[key] = self._values.get(key, 0.0) + amount

    def value(self, **labels: str) -> float:
        return float(self._values.get(self._key(labels), 0.0))

    def render(self) -> list[str]:
        with self._lock:
            items = sorted(self._values.items())
        return self.header() + [f"{self.name}{_labels(self.labelnames, k)} {_num(v)}" for k, v in items]


class Gauge(Counter):
    kind = "gauge"

    def set(self, value: float, **labels: str) -> None:
        key = self._key(labels)
        with self._lock:
            self._values[key] = float(value)


class Histogram(_Metric):
    kind = "histogram"

    def __init__(self, name: str, help_text: str, buckets: Sequence[float], labelnames: Sequence[str] = ()):
        super().__init__(name, help_text, labelnames)
        self.buckets = tuple(sorted(float(b) for b in buckets))

    def observe(self, value: float, **labels: str) -> None:
        key = self._key(labels)
        with self._lock:
            counts, total = self._values.get(key, ([0] * (len(self.buckets) + 1), 0.0))
            i = next((i for i, b in enumerate(self.buckets) if value <= b), len(self.buckets))
            counts[i] += 1
            self._values[key] = (counts, total + float(value))

    def count(self, **labels: str) -> int:
        v = self._values.get(self._key(labels))
        return 0 if v is None else sum(v[0])

    def render(self) -> list[str]:
        with self._lock:
            items = sorted((k, (list(c), s)) for k, (c, s) in self._values.items())
        lines = self.header()
        for key, (counts, total) in items:
            cum = 0
            for b, c in zip(self.buckets + (math.inf,), counts):
                cum += c
                le = 'le="' + _num(b) + '"'
                lines.append(f"{self.name}_bucket{_labels(self.labelnames, key, le)} {cum}")
            lines.append(f"{self.name}_sum{_labels(self.labelnames, key)} {_num(total)}")
            lines.append(f"{self.name}_count{_labels(self.labelnames, key)} {cum}")
        return lines


class Metrics:
    """The service's metrics; one instance per app."""

    def __init__(self) -> None:
        self.requests = Counter("pose_http_requests_total", "HTTP requests by route, method and status",
                                ("route", "method", "status"))
        self.latency = Histogram("pose_http_request_duration_seconds", "HTTP request latency",
                                 LATENCY_BUCKETS_S, ("route",))
        self.errors = Counter("pose_errors_total", "Problem responses by type", ("type",))
        self.batch_size = Histogram("pose_batch_size", "Targets per onnxruntime call", BATCH_BUCKETS)
        self.queue_wait = Histogram("pose_queue_wait_seconds", "Time a target waited for its batch",
                                    LATENCY_BUCKETS_S)
        self.inference = Histogram("pose_inference_seconds", "onnxruntime time per batch", LATENCY_BUCKETS_S)
        self.queue_depth = Gauge("pose_queue_depth", "Targets waiting for inference")
        self.targets = Counter("pose_targets_total", "Pose targets answered by outcome", ("outcome",))
        self.ready = Gauge("pose_ready", "1 when the model is loaded and warmed")
        self._all = (self.requests, self.latency, self.errors, self.batch_size, self.queue_wait,
                     self.inference, self.queue_depth, self.targets, self.ready)

    def render(self) -> str:
        return "\n".join(line for m in self._all for line in m.render()) + "\n"
