"""onnxruntime helpers shared by export, parity, quantisation and the latency bench.

Always set the thread counts explicitly: onnxruntime's default spins one thread per core, which on
two shared cores slows everyone down (DESIGN.md).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort


def ort_session(path, threads: int = 1, optimization: str = "all") -> ort.InferenceSession:
    """Returns a CPU InferenceSession with intra_op_num_threads=threads and one inter-op thread."""
    so = ort.SessionOptions()
    so.intra_op_num_threads = int(threads)
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = {
        "none": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
        "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
        "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
    }[optimization]
    so.log_severity_level = 3
    return ort.InferenceSession(str(Path(path)), so, providers=["CPUExecutionProvider"])


def run_pose(session: ort.InferenceSession, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Runs a pose graph on the inputs it declares (by name) and returns {output name: array}."""
    declared = [i.name for i in session.get_inputs()]
    missing = [n for n in declared if n not in inputs]
    if missing:
        raise KeyError(f"the graph needs inputs {missing}")
    feed = {n: np.ascontiguousarray(inputs[n], np.float32) for n in declared}
    names = [o.name for o in session.get_outputs()]
    return dict(zip(names, session.run(names, feed)))


class OrtEncoder:
    """The object encoder graph as a ``dclpose.core.feature_cache.Encoder``.

    Call: (points_norm (B, N_Y, 3), colors (B, N_Y, 3)) float32 -> model_features (B, N_Y, C).
    """

    def __init__(self, path, threads: int = 1) -> None:
        self.session = ort_session(path, threads)

    def __call__(self, points_norm: np.ndarray, colors: np.ndarray) -> np.ndarray:
        feed = {"points_model": np.ascontiguousarray(points_norm, np.float32),
                "colors_model": np.ascontiguousarray(colors, np.float32)}
        return self.session.run(["model_features"], feed)[0]
