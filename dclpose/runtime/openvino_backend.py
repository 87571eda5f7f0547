"""The pose graph on the OpenVINO runtime: fp32, int8, and mixed bf16 on AMX / AVX512-BF16 CPUs.

bf16 here is *mixed* precision, chosen by measurement (docs/BENCHMARKS.md, docs/RESULTS.md): the
convolutions and the large matrix products (``is_heavy``: nearly all of the graph's FLOPs) take
bf16 inputs and accumulate in fp32 on the AMX tiles; everything else (softmax over
correspondences, the confidence-weighted sums, the rotation and translation heads, the 6D ->
rotation Gram-Schmidt, the pose composition of the refinement) stays fp32. OpenVINO's own
``INFERENCE_PRECISION_HINT=bf16`` runs the whole graph in bf16: on 64 of the demo model's
test_masks crops that left R off orthonormal by up to 0.06 and moved the rotation of the
asymmetric objects a median 1.36 deg (p90 3.0) from fp32, against 0.13 deg (p90 0.27) mixed, R
orthonormal to fp32 precision since the rotation algebra stays fp32 (bench/bf16_drift.py).

The mixing is explicit in the graph (Convert nodes around each heavy op, compiled with an fp32
inference precision) rather than per-node runtime hints, which the CPU plugin ignores for bf16.
The object encoder comes here at fp32 only (``dclpose.runtime.sessions``).
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from dclpose.runtime.sessions import SessionConfig

MIN_BF16_DIM = 16  # a MatMul computes in bf16 only if M, K and N are all at least this (is_heavy)
BF16_REGION_OPS = ("Relu", "Add", "Maximum", "MaxPool")  # bf16 only between two heavy ops (mix_bf16)


def _core():
    import openvino as ov

    return ov.Core()


def _mnk(op) -> tuple[int | None, int | None, int | None]:
    """(M, K, N) of a MatMul from its static input shapes (None where a dimension is dynamic or the
    input is a vector)."""

    def dims(i: int) -> list[int | None]:
        shape = op.input(i).get_partial_shape()
        if shape.rank.is_dynamic:
            return []
        return [d.get_length() if d.is_static else None for d in shape]

    a, b = dims(0), dims(1)
    if len(a) < 2 or len(b) < 2:
        return None, None, None
    attrs = op.get_attributes()
    m, k = (a[-1], a[-2]) if attrs.get("transpose_a") else (a[-2], a[-1])
    n = b[-2] if attrs.get("transpose_b") else b[-1]
    return m, k, n


def is_heavy(op, min_dim: int = MIN_BF16_DIM) -> bool:
    """A convolution, or a matrix product whose M, K and N are all static and >= `min_dim`: the
    products that hold the FLOPs. The small ones stay fp32: the 6D rotation and translation heads
    (N = 6, 3), the rotation compositions and point transforms (K = 3), the per-sample pooled MLPs
    and weighted sums (M = the batch, or 1)."""
    kind = op.get_type_name()
    if kind == "Convolution":
        return True
    if kind != "MatMul":
        return False
    return all(d is not None and d >= min_dim for d in _mnk(op))


def mix_bf16(model, heavy=is_heavy, region: Sequence[str] = BF16_REGION_OPS) -> int:
    """Rewrites `model` (an ``openvino.Model``) in place so its matrix products compute in bf16.

    In topological order: each fp32 op for which `heavy(op)` is true takes bf16 inputs (a Convert where its input is
    fp32) and gives a bf16 output; an op of `region` joins when every non-constant input is
    already bf16 (a bias Add or a ReLU between two matrix products stays in bf16 instead of paying
    two Converts); every other consumer of a bf16 output reads it through one Convert back to fp32.
    Returns the number of ops computing in bf16."""
    import openvino.opset13 as ops
    from openvino import Type

    in_bf16: set[str] = set()  # friendly names of the ops that now compute in bf16
    for op in list(model.get_ordered_ops()):
        kind = op.get_type_name()
        if op.get_output_size() != 1 or op.get_output_element_type(0) != Type.f32:
            continue
        sources = [op.input(i).get_source_output() for i in range(op.get_input_size())]
        if kind in region:
            feeders = [s for s in sources if s.get_node().get_type_name() != "Constant"]
            if not feeders or not all(s.get_node().get_friendly_name() in in_bf16 for s in feeders):
                continue
        elif not heavy(op):
            continue
        for i, src in enumerate(sources):
            if src.get_element_type() == Type.f32 and src.get_node().get_friendly_name() not in in_bf16:
                op.input(i).replace_source_output(ops.convert(src, "bf16").output(0))
        op.validate_and_infer_types()
        in_bf16.add(op.get_friendly_name())
    for op in list(model.get_ordered_ops()):
        if op.get_friendly_name() not in in_bf16:
            continue
        outside = [c for c in op.output(0).get_target_inputs() if c.get_node().get_friendly_name() not in in_bf16]
        if outside:
            back = ops.convert(op.output(0), "f32")
            for c in outside:
                c.replace_source_output(back.output(0))
    model.validate_nodes_and_infer_types()
    return len(in_bf16)


def compile_properties(config: SessionConfig, streams: int = 1) -> dict:
    """The CPU plugin's properties: `threads` threads in one stream (or shared by ``streams``
    streams), fp32 inference precision (bf16 is explicit in the graph, ``mix_bf16``), threads not
    pinned to cores (the service's decoding and preprocessing share the same cores)."""
    threads = int(config.intra_op_threads)
    return {
        "INFERENCE_PRECISION_HINT": "f32",
        "INFERENCE_NUM_THREADS": threads,
        "NUM_STREAMS": max(1, min(int(streams), threads)),
        "PERFORMANCE_HINT": "LATENCY",
        "ENABLE_CPU_PINNING": False,
    }


class OvGraph:
    """A graph compiled by OpenVINO's CPU plugin; one infer request per calling thread.

    With ``config.streams`` > 1 it is compiled twice: for a lone call (all threads in one stream)
    and for calls that overlap (``streams`` streams sharing the threads): a call that starts while
    another is running takes the second, so under load the calls run side by side, each on fewer
    threads (cheaper per call than splitting one small graph over every core), and a call alone
    still gets every thread."""

    backend = "openvino"

    def __init__(self, path: str | Path, config: SessionConfig):
        core = _core()
        model = core.read_model(str(path))
        self.n_bf16_ops = mix_bf16(model) if config.precision == "bf16" else 0
        self.compiled = core.compile_model(model, "CPU", compile_properties(config))
        self.streams = max(1, min(int(config.streams), int(config.intra_op_threads)))
        self.compiled_shared = (
            core.compile_model(model, "CPU", compile_properties(config, self.streams)) if self.streams > 1 else None
        )
        self._in_flight = 0
        self._count_lock = threading.Lock()
        self.calls_shared = 0  # calls that overlapped another (ran on the shared-thread model)
        self.input_names = [i.get_any_name() for i in self.compiled.inputs]
        self.output_names = [o.get_any_name() for o in self.compiled.outputs]
        dims = [i.get_partial_shape()[0] for i in self.compiled.inputs if i.get_partial_shape().rank.get_length()]
        fixed = [d.get_length() for d in dims if d.is_static]
        self.static_batch = min(fixed) if fixed else None
        self._local = threading.local()

    def _request(self, shared: bool = False):
        name = "shared" if shared else "request"
        req = getattr(self._local, name, None)
        if req is None:
            compiled = self.compiled_shared if shared and self.compiled_shared is not None else self.compiled
            req = compiled.create_infer_request()
            setattr(self._local, name, req)
        return req

    def run(self, outputs: Sequence[str], feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        if self.compiled_shared is None:  # one stream (the default): no counting on the hot path
            return self._infer(self._request(), outputs, feeds)
        with self._count_lock:
            shared = self._in_flight > 0
            self._in_flight += 1
            self.calls_shared += int(shared)
        try:
            return self._infer(self._request(shared), outputs, feeds)
        finally:
            with self._count_lock:
                self._in_flight -= 1

    @staticmethod
    def _infer(req, outputs: Sequence[str], feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        req.infer({k: np.ascontiguousarray(v) for k, v in feeds.items()})
        # copies: the request's output tensors are reused by its next call
        return [np.array(req.get_tensor(name).data, copy=True) for name in outputs]
