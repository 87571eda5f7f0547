"""The service's Prometheus metrics, kept by ``prometheus_client`` in one registry per app.

Each app gets its own ``CollectorRegistry`` (not the library's global default one), so several
apps in one process, as in the tests, count apart. The classes here are thin adapters that keep
the service's call shape, labels as keyword arguments (``m.targets.inc(outcome="ok")``,
``m.latency.observe(dt, route=...)``, ``m.queue_depth.set(n)``), over ``prometheus_client``'s
``labels(...)`` children. prometheus_client is thread-safe: the batcher's worker thread observes
batch sizes while the event loop counts requests.

/metrics serves ``generate_latest(registry)``, the text format 0.0.4 (``CONTENT_TYPE``). Counters
and histograms export no ``*_created`` series: the families are exactly the ones listed in
docs/API.md.
"""

from __future__ import annotations

from collections.abc import Sequence

import prometheus_client
from prometheus_client import CollectorRegistry, generate_latest

try:  # the type of what generate_latest writes (prometheus_client's own ASGI/WSGI apps send it with it)
    from prometheus_client.exposition import CONTENT_TYPE_PLAIN_0_0_4 as CONTENT_TYPE
except ImportError:  # older releases: CONTENT_TYPE_LATEST was that same text format 0.0.4
    from prometheus_client import CONTENT_TYPE_LATEST as CONTENT_TYPE  # noqa: F401 (re-exported: routes/metrics.py)

LATENCY_BUCKETS_S = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256)

# No pose_*_created series beside each counter and histogram (a process-wide switch of the library).
prometheus_client.disable_created_metrics()


class _Family:
    """One prometheus_client metric, in ``registry`` (a registry of its own when None)."""

    _kind: type = prometheus_client.metrics.MetricWrapperBase

    def __init__(
        self,
        name: str,
        help_text: str,
        labelnames: Sequence[str] = (),
        *,
        registry: CollectorRegistry | None = None,
        **options,
    ) -> None:
        self.name, self.help, self.labelnames = name, help_text, tuple(labelnames)
        self.registry = CollectorRegistry() if registry is None else registry
        self._metric = self._kind(name, help_text, labelnames=self.labelnames, registry=self.registry, **options)

    def _child(self, labels: dict[str, str]):
        """The labelled child; ValueError unless ``labels`` names exactly this family's labels."""
        if not self.labelnames:
            if labels:
                raise ValueError(f"{self.name} takes no labels, got {sorted(labels)}")
            return self._metric
        if set(labels) != set(self.labelnames):
            raise ValueError(f"{self.name} takes labels {self.labelnames}, got {sorted(labels)}")
        return self._metric.labels(**{k: str(v) for k, v in labels.items()})

    def _sample(self, suffix: str, labels: dict[str, str]) -> float:
        self._child(labels)  # checks the label names
        value = self.registry.get_sample_value(self.name + suffix, {k: str(v) for k, v in labels.items()})
        return 0.0 if value is None else value

    def render(self) -> list[str]:
        """This family's lines of the text exposition."""
        return generate_latest(self._metric).decode("utf-8").splitlines()


class Counter(_Family):
    _kind = prometheus_client.Counter

    def inc(self, amount: float = 1.0, **labels: str) -> None:
        self._child(labels).inc(amount)

    def value(self, **labels: str) -> float:
        return self._sample("" if self.name.endswith("_total") else "_total", labels)


class Gauge(_Family):
    _kind = prometheus_client.Gauge

    def set(self, value: float, **labels: str) -> None:
        self._child(labels).set(value)

    def inc(self, amount: float = 1.0, **labels: str) -> None:
        self._child(labels).inc(amount)

    def value(self, **labels: str) -> float:
        return self._sample("", labels)


class Histogram(_Family):
    _kind = prometheus_client.Histogram

    def __init__(
        self,
        name: str,
        help_text: str,
        buckets: Sequence[float],
        labelnames: Sequence[str] = (),
        *,
        registry: CollectorRegistry | None = None,
    ) -> None:
        super().__init__(name, help_text, labelnames, registry=registry, buckets=tuple(buckets))
        self.buckets = tuple(sorted(float(b) for b in buckets))

    def observe(self, value: float, **labels: str) -> None:
        self._child(labels).observe(value)

    def count(self, **labels: str) -> int:
        return int(self._sample("_count", labels))


class Metrics:
    """The service's metrics; one instance, and one CollectorRegistry, per app."""

    def __init__(self) -> None:
        self.registry = r = CollectorRegistry()
        self.requests = Counter(
            "pose_http_requests_total",
            "HTTP requests by route, method and status",
            ("route", "method", "status"),
            registry=r,
        )
        self.latency = Histogram(
            "pose_http_request_duration_seconds", "HTTP request latency", LATENCY_BUCKETS_S, ("route",), registry=r
        )
        self.errors = Counter("pose_errors_total", "Problem responses by type", ("type",), registry=r)
        self.batch_size = Histogram("pose_batch_size", "Targets per onnxruntime call", BATCH_BUCKETS, registry=r)
        self.queue_wait = Histogram(
            "pose_queue_wait_seconds", "Time a target waited for its batch", LATENCY_BUCKETS_S, registry=r
        )
        self.inference = Histogram(
            "pose_inference_seconds", "onnxruntime time per batch", LATENCY_BUCKETS_S, registry=r
        )
        self.queue_depth = Gauge("pose_queue_depth", "Targets waiting for inference", registry=r)
        self.targets = Counter("pose_targets_total", "Pose targets answered by outcome", ("outcome",), registry=r)
        self.ready = Gauge("pose_ready", "1 when the model is loaded and warmed", registry=r)

    def exposition(self) -> bytes:
        """``generate_latest`` of this app's registry: what GET /metrics sends, as ``CONTENT_TYPE``."""
        return generate_latest(self.registry)

    def render(self) -> str:
        return self.exposition().decode("utf-8")
