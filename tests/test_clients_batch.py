"""The client library and the batch CLI against a live service (a random-init tiny model on a rendered
8-frame BOP split): answers equal the service's, outputs parse back, and killing the client or the
server mid-run then rerunning leaves every target in the CSV exactly once."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter

import httpx
import numpy as np
import pytest
from clients_support import N_FRAMES, ROOT, ServiceProcess, build_artefacts, quiet_env

from dclpose.clients.batch import main as batch_main
from dclpose.clients.client import AsyncPoseClient, PoseClient, PoseServiceError, PoseTarget, RetryPolicy
from dclpose.clients.evaluate import main as evaluate_main
from dclpose.clients.journal import read_journal
from dclpose.core.bop.results import HEADER, read_results_csv
from dclpose.core.bop.scene import BopScene
from dclpose.core.imageio import encode_depth, encode_mask, encode_rgb

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def artefacts(tmp_path_factory):
    return build_artefacts(tmp_path_factory.mktemp("clients"))


@pytest.fixture(scope="module")
def service(artefacts):
    with ServiceProcess(artefacts) as s:
        yield s


def planned_targets(root) -> Counter:
    """(im_id, obj_id) -> instances of the split, from its ground truth."""
    scene = BopScene(root / "test" / "000000")
    return Counter((im, g.obj_id) for im in scene.im_ids() for g in scene.gt(im))


def estimated_targets(jsonl) -> Counter:
    """(im_id, obj_id) -> targets the service answered with a pose, from the journal."""
    return Counter(
        (r["im_id"], t["object_id"])
        for r in read_journal(jsonl)
        for t in (r["response"] or {}).get("results", [])
        if t["R"] is not None
    )


def check_outputs(out, root):
    """The final CSV holds every estimated target exactly once, in the BOP format, matching the journal."""
    csv, jsonl = out / "results.csv", out / "results.jsonl"
    assert csv.read_text().splitlines()[0] == HEADER
    rows = read_results_csv(csv)
    records = read_journal(jsonl)
    keys = [(r["scene_id"], r["im_id"]) for r in records]
    assert len(keys) == len(set(keys)) == N_FRAMES  # one journal line per image
    got = Counter((r.im_id, r.obj_id) for r in rows)
    assert got == estimated_targets(jsonl)
    assert set(got) <= set(planned_targets(root)) and max(got.values()) == 1
    assert sum(got.values()) >= 0.75 * sum(planned_targets(root).values())  # most targets have enough pixels
    return rows, records


def batch_cmd(root, url, out, *extra) -> list[str]:
    return [
        "nice",
        "-n",
        "10",
        sys.executable,
        "-m",
        "dclpose.clients.batch",
        "--dataset",
        str(root),
        "--split",
        "test",
        "--url",
        url,
        "--out",
        str(out),
        "--no-progress",
        *extra,
    ]


def run_until_lines(cmd, jsonl, n_lines, timeout_s=60.0):
    """Starts cmd and returns (process, lines seen) once the journal has n_lines lines."""
    proc = subprocess.Popen(
        cmd, cwd=ROOT, env=quiet_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True
    )
    deadline = time.monotonic() + timeout_s
    lines = 0
    while time.monotonic() < deadline and proc.poll() is None:
        lines = jsonl.read_bytes().count(b"\n") if jsonl.is_file() else 0
        if lines >= n_lines:
            break
        time.sleep(0.01)
    return proc, lines


# ----------------------------------------------------------------------------- the library
def test_clients_answer_like_the_service(service, artefacts):
    scene = BopScene(artefacts / "test" / "000000")
    cam, rgb, depth = scene.camera(0), scene.rgb(0), scene.depth_raw(0)
    masks = [scene.mask_visib(0, k) for k in range(len(scene.gt(0)))]
    keep = [k for k, m in enumerate(masks) if m.sum() >= 100]
    targets = [PoseTarget(scene.gt(0)[k].obj_id, masks[k]) for k in keep]
    with PoseClient(service.url) as c:
        assert c.live() and c.ready()
        a = c.pose(rgb, depth, cam.K, targets, depth_scale_mm=cam.depth_scale_mm, seed=4, request_id="cl-1")
        objs = c.objects()
        assert [o.object_id for o in objs] == [1, 5, 7] and c.object(5).diameter_m == objs[1].diameter_m
        with pytest.raises(PoseServiceError) as e:
            c.object(99)
        assert (e.value.status, e.value.code) == (404, "unknown_object") and e.value.request_id
        with pytest.raises(PoseServiceError) as e:
            c.pose(
                rgb,
                depth,
                cam.K,
                [PoseTarget(99, masks[keep[0]])],
                depth_scale_mm=cam.depth_scale_mm,
                request_id="cl-404",
            )
        assert (e.value.status, e.value.code, e.value.request_id) == (404, "unknown_object", "cl-404")
    assert a.request_id == "cl-1" and a.model_version.startswith("dclnet-tiny-") and len(a.results) == len(keep)

    # the raw HTTP answer (t in mm) for the same inputs and seed
    spec = {
        "K": cam.K.reshape(-1).tolist(),
        "depth_unit": "scaled",
        "depth_scale_mm": cam.depth_scale_mm,
        "targets": [{"object_id": t.object_id, "mask": f"m{i}"} for i, t in enumerate(targets)],
        "options": {"t_unit": "mm", "seed": 4},
    }
    files = {
        "request": (None, json.dumps(spec), "application/json"),
        "rgb": ("rgb.png", encode_rgb(rgb)),
        "depth": ("depth.png", encode_depth(depth)),
    }
    files.update({f"m{i}": (f"m{i}.png", encode_mask(t.mask)) for i, t in enumerate(targets)})
    raw = httpx.post(service.url + "/v1/pose", files=files, timeout=30).json()["results"]
    for r, ref in zip(a.results, raw):
        assert r.object_id == ref["object_id"] and r.ok
        np.testing.assert_allclose(r.R, ref["R"], atol=1e-12)
        np.testing.assert_allclose(r.t_m * 1000, ref["t"], atol=1e-9)  # metres, always
        assert r.confidence == ref["confidence"] and r.n_points == ref["n_points"]

    async def go():
        async with AsyncPoseClient(service.url, retry=RetryPolicy(max_attempts=2)) as ac:
            return await ac.pose(rgb, depth, cam.K, targets, depth_scale_mm=cam.depth_scale_mm, seed=4)

    import asyncio

    b = asyncio.run(go())
    for r, s in zip(a.results, b.results):
        np.testing.assert_array_equal(r.R, s.R)
        np.testing.assert_array_equal(r.t_m, s.t_m)


# ----------------------------------------------------------------------------- the batch CLI
def test_batch_writes_bop_results_overlays_and_evaluates(service, artefacts, tmp_path, capsys):
    out = tmp_path / "run"
    argv = [
        "--dataset",
        str(artefacts),
        "--split",
        "test",
        "--url",
        service.url,
        "--out",
        str(out),
        "--no-progress",
        "--concurrency",
        "2",
        "--overlays",
        str(out / "vis"),
        "--overlay-sample",
        "2",
        "--evaluate",
        "--summary-json",
        str(out / "summary.json"),
    ]
    assert batch_main(argv) == 0
    text = capsys.readouterr().out
    rows, records = check_outputs(out, artefacts)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["images"]["estimated"] == N_FRAMES and summary["latency_ms"]["mean"] > 0
    assert summary["targets"]["estimated"] == len(rows)
    assert "ADD-S AUC (%, 0-10 cm)" in text and "mean over objects" in text and "throughput:" in text
    assert sorted(p.name for p in (out / "vis").iterdir()) == ["000000_000000.png", f"000000_{N_FRAMES - 1:06d}.png"]

    # every CSV row is the service's answer; the time is the image's, the same on all its rows
    by_key = {(r["scene_id"], r["im_id"]): r for r in records}
    assert len({r["request_id"] for r in records}) == N_FRAMES
    for row in rows:
        rec = by_key[(row.scene_id, row.im_id)]
        res = [t for t in rec["response"]["results"] if t["object_id"] == row.obj_id][0]
        np.testing.assert_allclose(row.R, res["R"], atol=1e-12)
        np.testing.assert_allclose(row.t_m * 1000, res["t"], atol=1e-6)
        assert row.score == res["confidence"]
        assert row.time_s == pytest.approx(rec["response"]["timing_ms"]["total"] / 1000)

    # a rerun finds everything done: no request, files unchanged
    before = (out / "results.csv").read_bytes(), (out / "results.jsonl").read_bytes()
    assert batch_main(argv[:-5] + ["--summary-json", str(out / "again.json")]) == 0
    again = json.loads((out / "again.json").read_text())
    assert again["images"] == {
        "planned": N_FRAMES,
        "skipped_already_done": N_FRAMES,
        "estimated": 0,
        "failed_permanent": 0,
        "failed_transient": 0,
    }
    assert ((out / "results.csv").read_bytes(), (out / "results.jsonl").read_bytes()) == before

    # the evaluation CLI prints the same table from the CSV alone
    assert (
        evaluate_main(
            [
                "--dataset",
                str(artefacts),
                "--split",
                "test",
                "--results",
                str(out / "results.csv"),
                "--model-dir",
                str(artefacts / "art"),
            ]
        )
        == 0
    )
    table = capsys.readouterr().out
    assert table.split("| object |", 1)[1] == text.split("| object |", 1)[1]


def test_client_killed_mid_run_resumes_without_redoing_or_duplicating(service, artefacts, tmp_path):
    out = tmp_path / "run"
    jsonl = out / "results.jsonl"
    proc, lines = run_until_lines(
        batch_cmd(artefacts, service.url, out, "--max-rate", "5", "--concurrency", "1"), jsonl, 2
    )
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(10)
    assert 2 <= lines < N_FRAMES, "the run should have been killed mid-way"
    done = read_journal(jsonl)
    # the worst moments a kill can hit: the last image's CSV rows half-written, a journal line half-written
    csv = out / "results.csv"
    text = csv.read_text()
    csv.write_text(text[: len(text) - 25])
    with open(jsonl, "ab") as f:
        f.write(b'{"scene_id":0,"im_id":7,"frame":"000000/0000')
    assert (
        batch_main(
            [
                "--dataset",
                str(artefacts),
                "--split",
                "test",
                "--url",
                service.url,
                "--out",
                str(out),
                "--no-progress",
                "--summary-json",
                str(out / "s.json"),
            ]
        )
        == 0
    )
    s = json.loads((out / "s.json").read_text())
    assert s["images"]["skipped_already_done"] == len(done)
    assert s["images"]["estimated"] == N_FRAMES - len(done)  # nothing redone
    assert s["notes"]["csv repaired from the journal"] == "appended"
    check_outputs(out, artefacts)


def test_server_killed_mid_run_and_restarted(artefacts, tmp_path):
    out = tmp_path / "run"
    jsonl = out / "results.jsonl"
    with ServiceProcess(artefacts, log_path=tmp_path / "service.log") as srv:
        retry = ["--max-attempts", "60", "--backoff", "0.05", "--max-backoff", "0.3", "--max-retry-after", "0.3"]
        proc, lines = run_until_lines(
            batch_cmd(artefacts, srv.url, out, "--max-rate", "5", "--concurrency", "2", "--timeout", "10", *retry),
            jsonl,
            2,
        )
        srv.kill()
        assert lines < N_FRAMES and proc.poll() is None, "the server should have been killed mid-run"
        time.sleep(0.3)
        srv.start()  # the same port
        try:
            rc = proc.wait(60)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
        log = proc.stdout.read().decode()
        assert rc == 0, log  # the retries bridged the outage
        first = read_journal(jsonl)
        assert len(first) == N_FRAMES and max(r["attempts"] for r in first) > 1  # some images were retried
        # a rerun after a complete run is a no-op; the final CSV holds every target exactly once
        assert (
            batch_main(
                ["--dataset", str(artefacts), "--split", "test", "--url", srv.url, "--out", str(out), "--no-progress"]
            )
            == 0
        )
    assert read_journal(jsonl) == first
    check_outputs(out, artefacts)


def test_service_gone_for_good_stops_early_with_one_line_and_resumes(artefacts, tmp_path):
    """With the service down for good, the batch stops after N images in a row fail to connect (the
    circuit breaker) with one clear line and exit 1, instead of spending the retry budget on every
    image; what it journaled is kept and a rerun against a live service completes the run."""
    out = tmp_path / "run"
    jsonl = out / "results.jsonl"
    with ServiceProcess(artefacts, log_path=tmp_path / "service.log") as srv:
        retry = ["--max-attempts", "2", "--backoff", "0.05", "--max-backoff", "0.05", "--timeout", "5"]
        proc, lines = run_until_lines(
            batch_cmd(
                artefacts,
                srv.url,
                out,
                "--max-rate",
                "5",
                "--concurrency",
                "1",
                "--max-consecutive-failures",
                "2",
                *retry,
            ),
            jsonl,
            2,
        )
        srv.kill()
        assert lines < N_FRAMES and proc.poll() is None, "the server should have been killed mid-run"
        t0 = time.monotonic()
        try:
            rc = proc.wait(60)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
        waited = time.monotonic() - t0
        log = proc.stdout.read().decode()
        assert rc == 1, log
        error_lines = [ln for ln in log.splitlines() if ln.startswith("error:")]
        assert len(error_lines) == 1 and "2 images in a row could not connect" in error_lines[0], log
        assert "Traceback" not in log and waited < 30, (waited, log)
        kept = read_journal(jsonl)
        assert 0 < len(kept) < N_FRAMES and all(r["status"] == "ok" for r in kept)
        srv.start()  # the same port
        assert (
            batch_main(
                ["--dataset", str(artefacts), "--split", "test", "--url", srv.url, "--out", str(out), "--no-progress"]
            )
            == 0
        )
    final = read_journal(jsonl)
    assert len(final) == N_FRAMES and final[: len(kept)] == kept
    check_outputs(out, artefacts)


def test_frames_folder_and_segmenter_masks_give_the_same_rows(service, artefacts, tmp_path):
    scene = BopScene(artefacts / "test" / "000000")
    frames, seg = tmp_path / "frames", tmp_path / "seg" / "000000"
    for sub in ("rgb", "depth", "masks"):
        (frames / sub).mkdir(parents=True)
    seg.mkdir(parents=True)
    cam = scene.camera(0)
    (frames / "camera.json").write_text(
        json.dumps({"K": cam.K.reshape(-1).tolist(), "depth_scale_mm": cam.depth_scale_mm})
    )
    for im in scene.im_ids():
        shutil.copy(scene.rgb_path(im), frames / "rgb" / f"{im:06d}.png")
        shutil.copy(scene.depth_path(im), frames / "depth" / f"{im:06d}.png")
        for k, g in enumerate(scene.gt(im)):
            shutil.copy(scene.mask_path(im, k, visib=True), frames / "masks" / f"{im:06d}_{g.obj_id}_{k}.png")
            shutil.copy(scene.mask_path(im, k, visib=True), seg / f"{im:06d}_{g.obj_id:06d}_{k:06d}.png")
    common = ["--url", service.url, "--no-progress"]
    assert batch_main(["--dataset", str(artefacts), "--out", str(tmp_path / "bop"), *common]) == 0
    assert batch_main(["--frames", str(frames), "--out", str(tmp_path / "fr"), *common]) == 0
    assert (
        batch_main(
            ["--dataset", str(artefacts), "--mask-dir", str(tmp_path / "seg"), "--out", str(tmp_path / "sg"), *common]
        )
        == 0
    )
    ref = read_results_csv(tmp_path / "bop" / "results.csv")
    key = lambda r: (r.im_id, r.obj_id)  # noqa: E731
    for name in ("fr", "sg"):
        got = read_results_csv(tmp_path / name / "results.csv")
        assert sorted(map(key, got)) == sorted(map(key, ref))
        refs = {key(r): r for r in ref}
        for r in got:  # the same inputs and seed: the same poses
            np.testing.assert_array_equal(r.R, refs[key(r)].R)
            np.testing.assert_array_equal(r.t_m, refs[key(r)].t_m)


def _workers(pid: int) -> list[int]:
    """Live worker processes of a service parent (its children started by multiprocessing's spawn:
    not the resource tracker it also starts), from /proc."""
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                stat = open(f"/proc/{d}/stat").read().rsplit(")", 1)[1].split()
                cmdline = open(f"/proc/{d}/cmdline", "rb").read()
            except OSError:
                continue
            if int(stat[1]) == pid and stat[0] != "Z" and b"spawn_main" in cmdline:
                out.append(int(d))
    return out


def _alive(pid: int) -> bool:
    try:
        return open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_two_worker_processes_answer_like_one_and_share_onboarded_objects(service, artefacts, tmp_path):
    """POSE_WORKERS=2: two service processes on one port answer what one process answers, an object
    onboarded through one is answered by both (the shared onboarding folder), the parent restarts
    nothing and stops both on SIGTERM."""
    scene = BopScene(artefacts / "test" / "000000")
    cam, rgb, depth = scene.camera(0), scene.rgb(0), scene.depth_raw(0)
    gts = [(g, scene.mask_visib(0, k)) for k, g in enumerate(scene.gt(0)) if scene.mask_visib(0, k).sum() >= 100]
    targets = [PoseTarget(g.obj_id, m) for g, m in gts]
    kw = dict(depth_scale_mm=cam.depth_scale_mm, seed=4)
    with PoseClient(service.url) as c:
        one = c.pose(rgb, depth, cam.K, targets, **kw)
    log = tmp_path / "workers.log"
    srv = ServiceProcess(
        artefacts, log_path=log, extra_env={"POSE_WORKERS": "2", "POSE_ONBOARD_DIR": str(tmp_path / "onboarded")}
    )
    with srv:
        assert srv.proc is not None
        workers = _workers(srv.proc.pid)
        assert len(workers) == 2, (workers, log.read_text()[-2000:])
        for _ in range(6):  # a new connection each: the kernel hands each to either process
            with PoseClient(srv.url) as c:
                two = c.pose(rgb, depth, cam.K, targets, **kw)
            assert len(two.results) == len(one.results) == len(targets)
            for a, b in zip(one.results, two.results):
                np.testing.assert_allclose(b.R, a.R, atol=1e-6)
                np.testing.assert_allclose(b.t_m, a.t_m, atol=1e-9)
        # object 77: the mesh of the first target's object, onboarded through one of the two
        g0, m0 = gts[0]
        mesh = artefacts / "models" / f"obj_{g0.obj_id:06d}.ply"
        r = httpx.post(
            srv.url + "/v1/objects",
            files={"mesh": ("m.ply", mesh.read_bytes(), "application/octet-stream")},
            data={"mesh_unit": "mm", "object_id": "77"},
            timeout=60,
        )
        assert r.status_code == 201, r.text
        # new connections until the process that did not onboard it has answered for it (its log says
        # it read the object from the folder): every answer, from either process, knows object 77
        deadline, answers = time.monotonic() + 60, 0
        while "objects onboarded by another process: [77]" not in log.read_text() or answers < 4:
            assert time.monotonic() < deadline and answers < 40, log.read_text()[-3000:]
            with PoseClient(srv.url) as c:
                assert c.object(77).source == "onboarded"
                res = c.pose(rgb, depth, cam.K, [PoseTarget(77, m0)], **kw).results[0]
            assert res.object_id == 77 and res.error is None and np.isfinite(res.R).all()
            answers += 1
        r = httpx.post(  # a second onboarding, through either process: the next id, no clash
            srv.url + "/v1/objects",
            files={"mesh": ("m.ply", mesh.read_bytes(), "application/octet-stream")},
            data={"mesh_unit": "mm"},
            timeout=60,
        )
        assert r.status_code == 201 and r.json()["object_id"] == 78, r.text
    assert srv.proc.returncode is not None  # the parent stopped on SIGTERM (ServiceProcess.stop) ...
    deadline = time.monotonic() + 15
    while any(_alive(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not [p for p in workers if _alive(p)]  # ... and so did both workers
