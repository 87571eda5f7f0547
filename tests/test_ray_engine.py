"""The batch CLI's Ray engine (clients/ray_engine.py) against its HTTP engine on the same rendered
8-frame BOP split and random-init tiny model: the same targets, R and t within float32 noise, the
same CSV header and journal fields (plus the documented ray-only ones), and a resumable run.

One local Ray instance (2 CPUs) serves the whole module; the CLI runs as a subprocess that joins
it with --ray-address (the cluster path), each run under a timeout."""

import json
import subprocess
import sys
import textwrap
from collections import Counter

import numpy as np
import pytest
from clients_support import N_FRAMES, ROOT, ServiceProcess, build_artefacts, quiet_env

from dclpose.clients.batch import main as batch_main
from dclpose.clients.journal import read_journal
from dclpose.core.bop.results import HEADER, read_results_csv

pytestmark = pytest.mark.slow

RUN_TIMEOUT_S = 240


@pytest.fixture(scope="module")
def artefacts(tmp_path_factory):
    return build_artefacts(tmp_path_factory.mktemp("ray_engine"))


@pytest.fixture(scope="module")
def http_out(artefacts, tmp_path_factory):
    """The reference: the HTTP engine against a live service on 127.0.0.1 (stopped before Ray starts)."""
    out = tmp_path_factory.mktemp("http")
    with ServiceProcess(artefacts) as s:
        assert (
            batch_main(
                [
                    "--dataset",
                    str(artefacts),
                    "--split",
                    "test",
                    "--url",
                    s.url,
                    "--out",
                    str(out),
                    "--no-progress",
                    "--concurrency",
                    "2",
                ]
            )
            == 0
        )
    return out


@pytest.fixture(scope="module")
def ray_address():
    ray = pytest.importorskip("ray", reason="the ray extra is not installed (pip install -e '.[ray]')")
    ray.init(
        num_cpus=2,
        include_dashboard=False,
        object_store_memory=96 * 1024 * 1024,
        logging_level="WARNING",
        runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}},
    )
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()


def ray_batch(artefacts, address, out, *extra) -> dict:
    """Runs the Ray engine in a subprocess joined to the module's instance; returns its summary."""
    cmd = [
        "nice",
        "-n",
        "10",
        sys.executable,
        "-m",
        "dclpose.clients.batch",
        "--dataset",
        str(artefacts),
        "--split",
        "test",
        "--engine",
        "ray",
        "--model-dir",
        str(artefacts / "art"),
        "--ray-address",
        address,
        "--ray-workers",
        "2",
        "--ray-batch-size",
        "2",
        "--out",
        str(out),
        "--no-progress",
        "--summary-json",
        str(out / "summary.json"),
        *extra,
    ]
    (out / "summary.json").unlink(missing_ok=True)
    p = subprocess.run(cmd, cwd=ROOT, env=quiet_env(), capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    assert p.returncode == 0, p.stdout + p.stderr
    return json.loads((out / "summary.json").read_text())


def test_ray_engine_matches_http_and_resumes(artefacts, http_out, ray_address, tmp_path):
    out = tmp_path / "ray"
    out.mkdir()
    # a first run stopped after 3 images, then the rest: nothing redone, nothing duplicated
    first = ray_batch(artefacts, ray_address, out, "--limit", "3")
    assert first["images"]["estimated"] == 3 and first["notes"]["ray workers"] == 2
    second = ray_batch(artefacts, ray_address, out)
    assert second["images"] == {
        "planned": N_FRAMES,
        "skipped_already_done": 3,
        "estimated": N_FRAMES - 3,
        "failed_permanent": 0,
        "failed_transient": 0,
    }
    # a third finds everything done: Ray is not even started, the files are unchanged
    before = (out / "results.csv").read_bytes(), (out / "results.jsonl").read_bytes()
    third = ray_batch(artefacts, ray_address, out)
    assert third["images"]["skipped_already_done"] == N_FRAMES and third["images"]["estimated"] == 0
    assert ((out / "results.csv").read_bytes(), (out / "results.jsonl").read_bytes()) == before

    # the same CSV as the HTTP engine's: header, targets, poses (float32 onnxruntime, other batch shapes)
    for d in (out, http_out):
        assert (d / "results.csv").read_text().splitlines()[0] == HEADER
    key = lambda r: (r.scene_id, r.im_id, r.obj_id)  # noqa: E731
    http_rows = read_results_csv(http_out / "results.csv")
    ref = {key(r): r for r in http_rows}
    got = read_results_csv(out / "results.csv")
    assert Counter(map(key, got)) == Counter(map(key, http_rows)) and max(Counter(map(key, got)).values()) == 1
    assert len(ref) >= 0.75 * 3 * N_FRAMES  # most targets have enough pixels
    for r in got:
        h = ref[key(r)]
        np.testing.assert_allclose(r.R, h.R, rtol=0, atol=1e-4)
        np.testing.assert_allclose(r.t_m * 1e3, h.t_m * 1e3, rtol=0, atol=1e-3)  # mm
        assert r.score == pytest.approx(h.score, abs=1e-5)

    # the same journal records, but for the documented differences
    http_recs = {(r["scene_id"], r["im_id"]): r for r in read_journal(http_out / "results.jsonl")}
    ray_recs = read_journal(out / "results.jsonl")
    assert sorted((r["scene_id"], r["im_id"]) for r in ray_recs) == sorted(http_recs)
    for rec in ray_recs:
        h = http_recs[(rec["scene_id"], rec["im_id"])]
        assert set(rec) == set(h) | {"engine", "worker"}
        assert rec["engine"] == "ray" and rec["url"] is None and rec["attempts"] == 1 and rec["worker"]
        assert rec["status"] == h["status"] == "ok" and rec["targets"] == h["targets"]
        assert rec["model_version"] == h["model_version"]
        timing = rec["response"]["timing_ms"]
        assert set(timing) == set(h["response"]["timing_ms"]) - {"queue"} | {"read"}
        assert rec["time_s"] == pytest.approx(timing["total"] / 1e3) and rec["time_s"] > 0
        rows = [r for r in got if (r.scene_id, r.im_id) == (rec["scene_id"], rec["im_id"])]
        assert len(rows) == len(rec["csv_rows"]) and all(r.time_s == pytest.approx(rec["time_s"]) for r in rows)
        for a, b in zip(rec["response"]["results"], h["response"]["results"], strict=True):
            assert a["object_id"] == b["object_id"] and a["mask"] == b["mask"]
            assert (a.get("error") or {}).get("code") == (b.get("error") or {}).get("code")
            assert [w["code"] for w in a.get("warnings", [])] == [w["code"] for w in b.get("warnings", [])]
            if a.get("R") is not None:
                assert a["n_points"] == b["n_points"]
                np.testing.assert_allclose(a["quat_wxyz"], b["quat_wxyz"], rtol=0, atol=1e-4)
                assert a["fit_score"] == pytest.approx(b["fit_score"], abs=1.5 / 64)


NO_RAY = textwrap.dedent("""
    import sys
    from importlib.abc import MetaPathFinder

    class Block(MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] == "ray":
                raise ImportError("no ray here")

    sys.meta_path.insert(0, Block())
    import dclpose.clients.batch, dclpose.clients.ray_engine  # importable without ray
    from dclpose.clients.batch import main
    rc = main(sys.argv[1:])
    assert "ray" not in sys.modules
    sys.exit(rc)
""")


def test_ray_engine_without_ray_or_model_dir_is_a_usage_error(artefacts, tmp_path):
    base = [
        "--dataset",
        str(artefacts),
        "--split",
        "test",
        "--out",
        str(tmp_path / "o"),
        "--no-progress",
        "--engine",
        "ray",
    ]
    p = subprocess.run(
        [sys.executable, "-c", NO_RAY, *base, "--model-dir", str(artefacts / "art")],
        cwd=ROOT,
        env=quiet_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 2 and "pip install 'dclpose[ray]'" in p.stderr, p.stdout + p.stderr
    assert not (tmp_path / "o").exists()  # refused before any output was opened
    assert batch_main(base) == 2  # no --model-dir
    assert batch_main(base + ["--model-dir", str(tmp_path)]) == 2  # not an artefact folder
    assert batch_main(base[:-2] + ["--model-dir", str(artefacts / "art")]) == 2  # --model-dir with --engine http
