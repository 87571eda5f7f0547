"""The one place inference sessions are made: backend, precision, threads, spinning.

Every driver (the service, the Ray engine, export parity, ``dclpose.model.predict``, the benchmarks)
builds its graphs here, so a setting measured once holds everywhere (docs/BENCHMARKS.md: on 2 cores,
spinning intra-op threads slow decoding and preprocessing).

Backends (``SessionConfig.backend``):

- ``onnxruntime``: the CPU execution provider; fp32, or the shipped int8 QDQ graph. A base
  dependency, so every pip install has it (the service image ships openvino instead).
- ``openvino``: the OpenVINO runtime (``pip install dclpose[openvino]``), reading the same ONNX file;
  fp32, int8, and bf16 on CPUs with AMX / AVX512-BF16 (``dclpose.runtime.openvino_backend``).
- ``auto``: openvino where it is installed and either the CPU has native bf16 or onnxruntime is
  absent; else onnxruntime.

Precisions (``SessionConfig.precision``): ``fp32``; ``int8`` (the artefact's ``pose_int8.onnx``);
``bf16`` (openvino only); ``auto``: bf16 where the backend and CPU give it natively, else fp32.
Only the pose graph takes the precision: the object encoder runs fp32 on the same backend (its
features are cached; they must not depend on a speed setting).

``SessionConfig()`` itself means onnxruntime fp32 (what export parity and the tests compare
against); the runtime's default (``dclpose.runtime.config.RuntimeConfig``) is ``auto`` / ``auto``.
"""

from __future__ import annotations

import functools
import importlib.util
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    import onnxruntime as ort

BACKENDS = ("auto", "onnxruntime", "openvino")
PRECISIONS = ("auto", "fp32", "bf16", "int8")


def available_cpus() -> int:
    """Returns the CPUs this process may run on (the container's, not the host's)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not on Linux
        return max(1, os.cpu_count() or 1)


@functools.cache
def _cpuinfo() -> dict[str, str]:
    """The first processor's fields of /proc/cpuinfo (empty where there is none)."""
    out: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if not line.strip():
                    break  # the end of the first processor's block
                key, _, value = line.partition(":")
                out.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    return out


def cpu_flags() -> frozenset[str]:
    """Returns the CPU feature flags of /proc/cpuinfo (empty where there is none)."""
    return frozenset(_cpuinfo().get("flags", "").split())


def cpu_has_native_bf16() -> bool:
    """True where the CPU multiplies bf16 in hardware (AMX-BF16 or AVX512-BF16)."""
    return bool({"amx_bf16", "avx512_bf16"} & cpu_flags())


def cpu_model() -> str:
    """Returns the CPU's model name of /proc/cpuinfo ("unknown CPU" where there is none)."""
    return " ".join(_cpuinfo().get("model name", "").split()) or "unknown CPU"


#: the CPU features the backends' speed depends on, in the order cpu_summary names them
_FEATURES = (("avx2", "AVX2"), ("avx512f", "AVX-512"), ("avx512_vnni", "VNNI"), ("avx512_bf16", "AVX512-BF16"))


def cpu_summary(flags: frozenset[str] | None = None, model: str | None = None) -> str:
    """One line saying which machine a figure was measured on, e.g. ``AMD EPYC, 2 CPUs: AVX2, no
    AVX-512, no AMX (no native bf16)``: hosts of one VM type differ (docs/BENCHMARKS.md 0.11), and
    the pose graph's fastest path with them."""
    flags = cpu_flags() if flags is None else flags
    have = [name for flag, name in _FEATURES if flag in flags or (flag == "avx512_vnni" and "avx_vnni" in flags)]
    missing = [name for flag, name in _FEATURES[:2] if name not in have]
    amx = "AMX" if "amx_bf16" in flags else "no AMX"
    bf16 = "native bf16" if {"amx_bf16", "avx512_bf16"} & flags else "no native bf16"
    parts = [*have, *(f"no {m}" for m in missing), amx]
    return f"{model or cpu_model()}, {available_cpus()} CPUs: {', '.join(parts)} ({bf16})"


def _installed(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # an import hook that refuses it, a broken install
        return False


def openvino_installed() -> bool:
    return _installed("openvino")


def onnxruntime_installed() -> bool:
    return _installed("onnxruntime")


@dataclass(frozen=True)
class SessionConfig:
    """``threads`` intra-op threads (0 = the CPUs this process may use); ``spinning``: whether
    onnxruntime's threads busy-wait between calls (off: a lone call can be slightly slower, but the
    threads no longer take the cores that decoding and preprocessing need); ``providers`` in
    onnxruntime's order of preference; ``backend`` and ``precision`` of the pose graph (module doc);
    ``streams``: pose-graph calls that may run at once (openvino: a call that starts while another
    runs goes to a second compiled model of ``streams`` streams sharing the ``threads``, so two
    overlapping calls run side by side on their own threads, while a lone call keeps all of them;
    onnxruntime: calls share its one intra-op pool)."""

    threads: int = 0
    spinning: bool = False
    providers: tuple[str, ...] = ("CPUExecutionProvider",)
    backend: str = "onnxruntime"
    precision: str = "fp32"
    streams: int = 1

    def __post_init__(self):
        if int(self.streams) < 1:
            raise ValueError(f"streams must be >= 1, got {self.streams}")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend {self.backend!r} is not one of {BACKENDS}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision {self.precision!r} is not one of {PRECISIONS}")

    @property
    def intra_op_threads(self) -> int:
        return int(self.threads) or available_cpus()

    def resolved(self) -> SessionConfig:
        """Returns this config with ``auto`` replaced by what this machine gives; raises ValueError
        for a combination it cannot run (bf16 on onnxruntime or on a CPU without native bf16,
        openvino not installed)."""
        backend, precision = self.backend, self.precision
        if backend == "auto":
            use_ov = openvino_installed() and (cpu_has_native_bf16() or not onnxruntime_installed())
            backend = "openvino" if use_ov else "onnxruntime"
        if precision == "auto":
            precision = "bf16" if backend == "openvino" and cpu_has_native_bf16() else "fp32"
        if backend == "openvino" and not openvino_installed():
            raise ValueError("backend 'openvino' needs the openvino package: pip install 'dclpose[openvino]'")
        if backend == "onnxruntime" and not onnxruntime_installed():
            raise ValueError("backend 'onnxruntime' needs the onnxruntime package (or POSE_BACKEND=openvino)")
        if precision == "bf16":
            if backend != "openvino":
                raise ValueError("precision 'bf16' needs the openvino backend (onnxruntime's CPU provider has no bf16)")
            if not cpu_has_native_bf16():
                raise ValueError("precision 'bf16' needs a CPU with AMX-BF16 or AVX512-BF16; this one has neither")
        return SessionConfig(self.threads, self.spinning, self.providers, backend, precision, self.streams)

    @property
    def label(self) -> str:
        """``backend/precision`` of the resolved config, e.g. ``openvino/bf16`` (logs, /v1/info)."""
        r = self.resolved()
        return f"{r.backend}/{r.precision}"


def limit_blas_threads(threads: int) -> int | None:
    """Caps numpy's BLAS (OpenBLAS) threads for this process; returns the cap set, None where no BLAS
    library was found. 0 leaves BLAS as it is.

    Why: the runtime's numpy work (ICP, fit scores, preprocessing) does small products that gain
    nothing from threads, and OpenBLAS's idle threads busy-wait on the cores the graphs run on. On
    the 2-core dev machine (docs/BENCHMARKS.md) capping them at 1 took the service's p50 at
    concurrency 1 from 22.8 to 15.7 ms and its CPU per object from 45 to 22 ms; the graph's own
    time in the service fell from 12.3 to 7.2 ms, its time alone.
    """
    if threads <= 0:
        return None
    from threadpoolctl import threadpool_info, threadpool_limits

    if not any(i.get("user_api") == "blas" for i in threadpool_info()):
        return None
    threadpool_limits(int(threads), user_api="blas")  # not as a context: the cap stays for the process
    return int(threads)


class Graph(Protocol):
    """One compiled graph, whatever the backend: inputs by name, outputs as float arrays."""

    input_names: list[str]
    output_names: list[str]
    static_batch: int | None  # the fixed first dimension of the inputs, None where it is dynamic

    def run(self, outputs: Sequence[str], feeds: dict[str, np.ndarray]) -> list[np.ndarray]: ...


def session_options(threads: int, spinning: bool = False) -> ort.SessionOptions:
    """Returns CPU session options: `threads` intra-op threads, one inter-op thread, sequential
    execution, all graph optimisations."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    opts.intra_op_num_threads = int(threads)
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return opts


def build_session(path: str | Path | bytes, config: SessionConfig = SessionConfig()) -> ort.InferenceSession:
    """Returns an onnxruntime session of the graph at `path` (or serialized bytes) under `config`."""
    import onnxruntime as ort

    opts = session_options(config.intra_op_threads, config.spinning)
    model = path if isinstance(path, bytes) else str(path)
    return ort.InferenceSession(model, opts, providers=list(config.providers))


class OrtGraph:
    """A graph on onnxruntime's CPU provider."""

    backend = "onnxruntime"

    def __init__(self, path: str | Path | bytes, config: SessionConfig = SessionConfig()):
        self.session = build_session(path, config)
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.output_names = [o.name for o in self.session.get_outputs()]
        dims = [i.shape[0] for i in self.session.get_inputs() if i.shape]
        fixed = [d for d in dims if isinstance(d, int)]
        self.static_batch = min(fixed) if fixed else None

    def run(self, outputs: Sequence[str], feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        return self.session.run(list(outputs), feeds)


def open_graph(path: str | Path, config: SessionConfig = SessionConfig(), fp32: bool = False) -> Graph:
    """Returns the graph at `path` on `config`'s (resolved) backend and precision (``fp32``: at fp32
    whatever the precision, as the object encoder runs).

    The precision here is how the graph computes (``bf16``: openvino's mixed precision); which file
    holds an int8 graph is the artefact folder's business (``dclpose.runtime.loading``).
    """
    r = config.resolved()
    if fp32:
        r = SessionConfig(r.threads, r.spinning, r.providers, r.backend, "fp32")
    if r.backend == "openvino":
        from dclpose.runtime.openvino_backend import OvGraph

        return OvGraph(path, r)
    return OrtGraph(path, r)
