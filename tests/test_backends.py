"""Inference backends (dclpose.runtime.sessions / openvino_backend): choosing, mixing, agreeing.

The OpenVINO tests run where the `openvino` extra is installed (the dev install has it) and skip
elsewhere; the bf16 ones also need a CPU with native bf16 (AMX or AVX512-BF16).
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

from dclpose.core.rotations import is_rotation_matrix
from dclpose.runtime import sessions
from dclpose.runtime.sessions import SessionConfig, open_graph

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "artifacts" / "demo"

needs_openvino = pytest.mark.skipif(not sessions.openvino_installed(), reason="the openvino extra is not installed")
needs_bf16 = pytest.mark.skipif(
    not (sessions.openvino_installed() and sessions.cpu_has_native_bf16()), reason="no openvino or no native bf16 CPU"
)


def _no_openvino(monkeypatch):
    monkeypatch.setattr(sessions, "openvino_installed", lambda: False)


def test_bad_backend_or_precision_is_refused():
    with pytest.raises(ValueError, match="backend"):
        SessionConfig(backend="tensorrt")
    with pytest.raises(ValueError, match="precision"):
        SessionConfig(precision="fp16")


def test_auto_falls_back_to_onnxruntime_fp32_without_openvino(monkeypatch):
    _no_openvino(monkeypatch)
    r = SessionConfig(backend="auto", precision="auto").resolved()
    assert (r.backend, r.precision) == ("onnxruntime", "fp32")
    with pytest.raises(ValueError, match="pip install"):
        SessionConfig(backend="openvino").resolved()


def test_auto_falls_back_without_native_bf16(monkeypatch):
    monkeypatch.setattr(sessions, "openvino_installed", lambda: True)
    monkeypatch.setattr(sessions, "cpu_flags", lambda: frozenset({"avx2", "avx512f"}))
    r = SessionConfig(backend="auto", precision="auto").resolved()
    assert (r.backend, r.precision) == ("onnxruntime", "fp32")
    r = SessionConfig(backend="openvino", precision="auto").resolved()
    assert (r.backend, r.precision) == ("openvino", "fp32")
    with pytest.raises(ValueError, match="AMX-BF16 or AVX512-BF16"):
        SessionConfig(backend="openvino", precision="bf16").resolved()


def test_auto_picks_openvino_bf16_on_amx(monkeypatch):
    monkeypatch.setattr(sessions, "openvino_installed", lambda: True)
    monkeypatch.setattr(sessions, "cpu_flags", lambda: frozenset({"avx512f", "amx_bf16", "amx_tile"}))
    r = SessionConfig(backend="auto", precision="auto").resolved()
    assert (r.backend, r.precision) == ("openvino", "bf16")
    assert SessionConfig(backend="auto", precision="int8").resolved().precision == "int8"


def test_bf16_on_onnxruntime_is_refused():
    with pytest.raises(ValueError, match="openvino backend"):
        SessionConfig(backend="onnxruntime", precision="bf16").resolved()


def _matmul_onnx(tmp_path: Path, m: int = 32, k: int = 64) -> Path:
    import onnx
    from onnx import TensorProto, helper

    graph = helper.make_graph(
        [helper.make_node("MatMul", ["a", "b"], ["y"]), helper.make_node("Add", ["y", "a"], ["z"])],
        "mm",
        [
            helper.make_tensor_value_info("a", TensorProto.FLOAT, [m, k]),
            helper.make_tensor_value_info("b", TensorProto.FLOAT, [k, k]),
        ],
        [helper.make_tensor_value_info("z", TensorProto.FLOAT, [m, k])],
    )
    path = tmp_path / "mm.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(path))
    return path


def _bf16_round(x: np.ndarray) -> np.ndarray:
    """x rounded to the nearest bf16 (ties to even), back as float32."""
    u = np.ascontiguousarray(x, np.float32).view(np.uint32).astype(np.uint64)
    u = (u + 0x7FFF + ((u >> 16) & 1)) >> 16 << 16
    return u.astype(np.uint32).view(np.float32)


@needs_bf16
def test_mixed_bf16_rounds_the_matmul_inputs_and_keeps_the_rest_fp32(tmp_path):
    pytest.importorskip("onnx")
    path = _matmul_onnx(tmp_path)
    rng = np.random.default_rng(0)
    a = rng.standard_normal((32, 64)).astype(np.float32)
    b = rng.standard_normal((64, 64)).astype(np.float32)
    g32 = open_graph(path, SessionConfig(1, backend="openvino", precision="fp32"))
    g16 = open_graph(path, SessionConfig(1, backend="openvino", precision="bf16"))
    assert g16.n_bf16_ops == 1 and g32.n_bf16_ops == 0  # type: ignore[attr-defined]
    (z32,) = g32.run(["z"], {"a": a, "b": b})
    (z16,) = g16.run(["z"], {"a": a, "b": b})
    exact = a.astype(np.float64) @ b.astype(np.float64) + a
    assert np.abs(z32 - exact).max() < 1e-4
    # bf16 inputs (8 significant bits: each rounded by <= 2^-9 relative), products accumulated in
    # fp32, the product stored as bf16: the error is bounded by sum |a_i b_i| 2^-8 + |y| 2^-8 ...
    bound = (np.abs(a).astype(np.float64) @ np.abs(b)) * 2.0**-8 + np.abs(exact) * 2.0**-8 + 1e-4
    assert (np.abs(z16 - exact) <= bound).all()
    assert np.abs(z16 - exact).max() > 1e-2  # ... which is not what fp32 gives: bf16 really ran


@needs_bf16
def test_small_matrix_products_stay_fp32(tmp_path):
    """The rotation compositions and point transforms (K = 3) and products with a dynamic or tiny
    dimension (the 6D head's N = 6, a batch-sized M) are not worth bf16 and are precision-sensitive."""
    pytest.importorskip("onnx")
    rng = np.random.default_rng(2)
    for m, k in ((32, 3), (4, 64)):
        g16 = open_graph(_matmul_onnx(tmp_path, m, k), SessionConfig(1, backend="openvino", precision="bf16"))
        assert g16.n_bf16_ops == 0, (m, k)  # type: ignore[attr-defined]
        a = rng.standard_normal((m, k)).astype(np.float32)
        b = rng.standard_normal((k, k)).astype(np.float32)
        (z,) = g16.run(["z"], {"a": a, "b": b})
        assert np.abs(z - (a.astype(np.float64) @ b + a)).max() < 1e-5


def _softmax_onnx(tmp_path: Path) -> Path:
    import onnx
    from onnx import TensorProto, helper

    graph = helper.make_graph(
        [helper.make_node("Softmax", ["x"], ["s"], axis=-1), helper.make_node("ReduceSum", ["s"], ["r"], keepdims=0)],
        "sm",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [4, 512])],
        [
            helper.make_tensor_value_info("s", TensorProto.FLOAT, [4, 512]),
            helper.make_tensor_value_info("r", TensorProto.FLOAT, []),
        ],
    )
    path = tmp_path / "sm.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(path))
    return path


@needs_bf16
def test_mixed_bf16_leaves_softmax_and_sums_in_fp32(tmp_path):
    """What openvino's own bf16 hint would round (softmax over correspondences, weighted sums) is
    fp32 in the mixed graph: equal to numpy's float64 to fp32 precision."""
    pytest.importorskip("onnx")
    g16 = open_graph(_softmax_onnx(tmp_path), SessionConfig(1, backend="openvino", precision="bf16"))
    x = np.random.default_rng(1).standard_normal((4, 512)).astype(np.float32) * 3
    s16, r16 = g16.run(["s", "r"], {"x": x})
    e = np.exp(x.astype(np.float64) - x.max(axis=1, keepdims=True))
    ref = e / e.sum(axis=1, keepdims=True)
    assert np.abs(s16 - ref).max() < 1e-6 and abs(float(r16) - 4.0) < 1e-4


def _demo_inputs(B: int, n_obs: int, n_model: int, dim: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "points_obs": (rng.standard_normal((B, n_obs, 3)) * 0.2).astype(np.float32),
        "colors_obs": rng.random((B, n_obs, 3), np.float32),
        "model_features": rng.standard_normal((B, n_model, dim)).astype(np.float32),
        "points_model": (rng.standard_normal((B, n_model, 3)) * 0.2).astype(np.float32),
    }


@needs_openvino
def test_openvino_fp32_agrees_with_onnxruntime_on_the_demo_pose_graph():
    from dclpose.core.artifacts import read_manifest

    m = read_manifest(DEMO)
    path = m.path(m.pose_files["fp32"])
    ort_g = open_graph(path, SessionConfig(1))
    ov_g = open_graph(path, SessionConfig(1, backend="openvino"))
    feeds = _demo_inputs(2, m.n_obs, m.n_model, m.model_feature_dim)
    feeds = {k: feeds[k] for k in ort_g.input_names}
    names = ["R", "t_norm", "pose_confidence"]
    for a, b in zip(ort_g.run(names, feeds), ov_g.run(names, feeds)):
        assert np.abs(a - b).max() < 2e-3, np.abs(a - b).max()


@needs_bf16
def test_bf16_network_returns_rotations_and_is_thread_safe():
    from dclpose.core.artifacts import read_manifest
    from dclpose.runtime.loading import load_network

    m = read_manifest(DEMO)
    net = load_network(m, SessionConfig(2, backend="openvino", precision="bf16"))
    assert net.model_version == m.model_version + "-bf16" and (net.backend, net.precision) == ("openvino", "bf16")
    f = _demo_inputs(3, m.n_obs, m.n_model, m.model_feature_dim, seed=1)
    ref = net.pose(f["points_obs"], f["colors_obs"], f["model_features"], f["points_model"])
    assert ref["R"].dtype == np.float64 and is_rotation_matrix(ref["R"], atol=1e-9).all()
    results: list = [None] * 4

    def work(i):
        results[i] = net.pose(f["points_obs"], f["colors_obs"], f["model_features"], f["points_model"])

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    for r in results:
        assert r is not None and np.array_equal(r["R"], ref["R"]) and np.array_equal(r["t_norm"], ref["t_norm"])


@needs_openvino
def test_overlapping_calls_take_the_shared_thread_model_with_equal_results():
    """streams=2: a call that starts while another runs goes to the second compiled model (threads
    shared by two streams); its answers equal the lone call's."""
    from dclpose.core.artifacts import read_manifest

    m = read_manifest(DEMO)
    g = open_graph(m.path(m.pose_files["fp32"]), SessionConfig(2, backend="openvino", streams=2))
    assert g.compiled_shared is not None and g.compiled_shared.get_property("NUM_STREAMS") == 2
    feeds = _demo_inputs(1, m.n_obs, m.n_model, m.model_feature_dim, seed=2)
    feeds = {k: feeds[k] for k in g.input_names}
    names = ["R", "t_norm"]
    ref = g.run(names, feeds)
    assert g.calls_shared == 0  # alone: the model with every thread
    results: list = [None] * 6
    go = threading.Barrier(6, timeout=30)

    def work(i):
        go.wait()
        for _ in range(5):
            results[i] = g.run(names, feeds)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert g.calls_shared > 0 and g._in_flight == 0
    for r in results:
        assert r is not None
        for a, b in zip(r, ref):
            assert np.abs(a - b).max() < 1e-4
    assert open_graph(m.path(m.pose_files["fp32"]), SessionConfig(2, backend="openvino")).compiled_shared is None
    with pytest.raises(ValueError, match="streams"):
        SessionConfig(streams=0)


def test_precision_picks_the_pose_file_and_the_version(monkeypatch):
    from dclpose.core.artifacts import ArtifactError, read_manifest
    from dclpose.runtime.loading import load_network, model_version_of, pose_file_key

    assert [pose_file_key(p) for p in ("fp32", "bf16", "int8")] == ["fp32", "fp32", "int8"]
    m = read_manifest(DEMO)
    assert model_version_of(m, "fp32") == m.model_version and model_version_of(m, "int8").endswith("-int8")
    net = load_network(m, SessionConfig(1, precision="int8"))
    assert net.model_version.endswith("-int8") and net.precision == "int8"
    m.pose_files.pop("int8")
    with pytest.raises(ArtifactError, match="int8 pose graph"):
        load_network(m, SessionConfig(1, precision="int8"))


def test_settings_read_backend_and_precision(monkeypatch):
    from dclpose.runtime.config import RuntimeSettings

    monkeypatch.setenv("POSE_BACKEND", "onnxruntime")
    monkeypatch.setenv("POSE_PRECISION", "int8")
    s = RuntimeSettings(_env_file=None)
    assert (s.runtime_config().session.backend, s.runtime_config().session.precision) == ("onnxruntime", "int8")
    monkeypatch.setenv("POSE_PRECISION", "fp64")
    with pytest.raises(ValueError):
        RuntimeSettings(_env_file=None)


def test_opening_a_model_caps_numpys_blas_threads():
    """OpenBLAS's idle threads busy-wait on the graphs' cores: open_model caps them (POSE_BLAS_THREADS)."""
    from threadpoolctl import threadpool_info, threadpool_limits

    from dclpose.runtime.config import RuntimeConfig
    from dclpose.runtime.loading import open_model
    from dclpose.runtime.sessions import limit_blas_threads

    if not any(i.get("user_api") == "blas" for i in threadpool_info()):
        pytest.skip("numpy has no BLAS library threadpoolctl can see")
    blas = lambda: [i["num_threads"] for i in threadpool_info() if i.get("user_api") == "blas"]  # noqa: E731
    before = blas()
    try:
        threadpool_limits(2, user_api="blas")
        assert limit_blas_threads(0) is None and blas() == [2] * len(before)  # 0: left as it is
        open_model(DEMO, RuntimeConfig(session=SessionConfig(1)))
        assert blas() == [1] * len(before)
    finally:
        threadpool_limits(max(before), user_api="blas")


def test_the_cpu_summary_names_what_the_backends_depend_on():
    """Every timing script records it (docs/BENCHMARKS.md 0.11: one VM type ran on an Intel host
    with AMX one day and on an AVX2-only AMD EPYC another, and the fastest graph differs)."""
    amd = sessions.cpu_summary(frozenset({"avx", "avx2", "fma"}), "AMD EPYC")
    assert amd.startswith("AMD EPYC, ") and "AVX2, no AVX-512, no AMX (no native bf16)" in amd
    intel = sessions.cpu_summary(
        frozenset({"avx2", "avx512f", "avx512_vnni", "avx512_bf16", "amx_bf16"}), "Intel(R) Xeon(R) Processor"
    )
    assert "AVX2, AVX-512, VNNI, AVX512-BF16, AMX (native bf16)" in intel and "no " not in intel
    assert f"{sessions.available_cpus()} CPUs" in sessions.cpu_summary()
    assert sessions.cpu_summary(frozenset(), "x").endswith("no AVX2, no AVX-512, no AMX (no native bf16)")
