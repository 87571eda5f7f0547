"""The one place onnxruntime sessions are made: threads, spinning, providers.

Every driver (the service, the Ray engine, export parity, ``dclpose.model.predict``, the benchmarks)
builds its sessions here, so a setting measured once (docs/BENCHMARKS.md: on 2 cores, spinning
intra-op threads slow decoding and preprocessing) holds everywhere. Other backends plug in here.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import onnxruntime as ort


def available_cpus() -> int:
    """Returns the CPUs this process may run on (the container's, not the host's)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not on Linux
        return max(1, os.cpu_count() or 1)


@dataclass(frozen=True)
class SessionConfig:
    """``threads`` intra-op threads (0 = the CPUs this process may use); ``spinning``: whether they
    busy-wait between calls (off: a lone call can be slightly slower, but the threads no longer take
    the cores that decoding and preprocessing need); ``providers`` in onnxruntime's order of preference."""

    threads: int = 0
    spinning: bool = False
    providers: tuple[str, ...] = ("CPUExecutionProvider",)

    @property
    def intra_op_threads(self) -> int:
        return int(self.threads) or available_cpus()


def session_options(threads: int, spinning: bool = False) -> ort.SessionOptions:
    """Returns CPU session options: `threads` intra-op threads, one inter-op thread, sequential
    execution, all graph optimisations."""
    opts = ort.SessionOptions()
    opts.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    opts.intra_op_num_threads = int(threads)
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return opts


def build_session(path: str | Path | bytes, config: SessionConfig = SessionConfig()) -> ort.InferenceSession:
    """Returns an onnxruntime session of the graph at `path` (or serialized bytes) under `config`."""
    opts = session_options(config.intra_op_threads, config.spinning)
    model = path if isinstance(path, bytes) else str(path)
    return ort.InferenceSession(model, opts, providers=list(config.providers))
