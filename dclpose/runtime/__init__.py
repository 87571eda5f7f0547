"""Torch-free inference, shared by every driver (the HTTP service, the Ray batch engine, export
parity, the benchmarks): onnxruntime sessions (``sessions``), the two graphs (``network``), the object
catalogue with its verified feature cache (``catalog``, ``loading``, ``onboarding``), frames decoded
and checked (``frames``), the per-target pipeline (``pipeline``) and ``PoseRuntime.estimate_frame``
(``estimator``), all configured by one ``RuntimeConfig`` (``config``). Failures raise
``errors.PoseError`` with a stable code; drivers map codes to what their users see.

Imports numpy, Pillow, onnxruntime and pydantic (the wire models of ``dclpose.api``) only.
"""
