"""Estimate every target of a BOP split (or a folder of frames) with the pose service, resumably.

Usage:
    python -m dclpose.clients.batch --dataset data/demo --split test --url http://127.0.0.1:8080 --out out/demo
    python -m dclpose.clients.batch --dataset data/demo --split test --engine ray --model-dir artifacts/demo \\
        --out out/demo
    python -m dclpose.clients.batch --dataset data/ycbv --split test --bop19-targets --mask-dir seg/ycbv \\
        --url http://pose-a:8080 --url http://pose-b:8080 --concurrency 8 --out out/ycbv
    python -m dclpose.clients.batch --frames captures/ --models-dir models/ --overlays out/vis --overlay-every 10 \\
        --out out/cap

Inputs (see clients/sources.py for the exact layouts): a BOP split with ground truth (targets
from scene_gt.json + mask_visib, optionally test_targets_bop19.json); the same split with
--mask-dir (a segmenter's masks, in BOP's mask_visib naming or <scene>/<im>_<obj_id>_<k>.png);
or --frames FOLDER (rgb/, depth/, masks/<stem>_<obj_id>_<k>.png, camera.json).

Targets that count: with ground truth, only the instances clients.evaluate scores are sent
(dclpose.core.bop.scene.TargetFilter: visib_fract >= 0.1 and >= 100 visible pixels by default, as
model.crops; --min-visib-fract, --min-px-visib, --all-targets change it for both the run and
--evaluate); the others are skipped and counted by reason in the summary's notes. Masks without
ground truth (--frames, obj naming) are all sent.

Outputs (in --out, or --csv / --jsonl):
    results.csv    BOP results: scene_id,im_id,obj_id,score,R,t,time (R row-major, t in mm,
                   time = the image's time in s, the same on every row of the image)
    results.jsonl  one line per completed image: everything the service returned (request id,
                   model version, per-target warnings and errors, timings) plus the image's CSV rows

Engines: --engine http (default) sends each image to the service; --engine ray runs the same
preprocessing and onnxruntime inference in Ray Data workers (local, or --ray-address auto for a
cluster), writing the same CSV and journal (clients/ray_engine.py lists the few record fields that
differ). Either engine resumes the other's outputs.

Kill it at any moment and run the same command again: completed images are skipped, a
half-written line is dropped, missing CSV rows are restored from the journal, nothing is
duplicated (clients/journal.py explains why). Images that failed transiently (service down,
timeouts, 429/503 after the retries) are not journaled, so a rerun retries them; the exit code
is then 1. Exit codes: 0 all done, 1 some images failed (see the summary), 2 bad arguments or
inputs, 130 interrupted (outputs valid; rerun to continue).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Protocol

import numpy as np
from tqdm import tqdm

from dclpose.clients.balancer import STRATEGIES, EndpointPool
from dclpose.clients.client import (
    DEFAULT_CROP_MARGIN_PX,
    DEFAULT_DEPTH_FORMAT,
    DEFAULT_RGB_FORMAT,
    DEPTH_FORMATS,
    RGB_FORMATS,
    ObjectInfo,
    PoseAnswer,
    PoseClient,
    PoseConnectionError,
    PoseServiceError,
    PoseTarget,
    RetryPolicy,
    new_request_id,
)
from dclpose.clients.journal import JournalError, ResultJournal
from dclpose.clients.sources import (
    MASK_NAMINGS,
    FrameJob,
    Plan,
    add_visibility_options,
    bop_plan,
    frames_plan,
    mask_dir_plan,
)
from dclpose.core.bop.results import PoseResult, format_row
from dclpose.core.bop.scene import MIN_PX_VISIB, MIN_VISIB_FRACT, TargetFilter

log = logging.getLogger("dclpose.clients.batch")

SCORES = ("confidence", "fit", "product")
ENGINES = ("http", "ray")
TIME_SOURCES = ("server", "client")


# ----------------------------------------------------------------------------- one image
@dataclass
class Outcome:
    """What one image's request gave: an answer, or an error (transient ones are not journaled)."""

    job: FrameJob
    answer: PoseAnswer | None = None
    url: str | None = None
    error: PoseServiceError | None = None
    transient: bool = False
    wall_s: float = 0.0  # request time including retries
    extra: dict = field(default_factory=dict)  # more journal fields (the ray engine: engine, worker)

    def failure(self) -> PoseServiceError:
        """Returns the error of an outcome without an answer (every such outcome has one)."""
        assert self.error is not None, f"{self.job.frame}: an outcome with neither an answer nor an error"
        return self.error


def estimate_frame(job: FrameJob, pool: EndpointPool, seed: int = 0, request_options: Mapping | None = None) -> Outcome:
    """Sends one frame and returns the outcome; never raises for service or file errors.

    ``request_options``: more keywords of ``PoseClient.pose`` (``crop``, ``crop_margin_px``,
    ``depth_format``, ``rgb_format``). By default the client cuts the images and masks to the
    targets' union box (decoding the files here) and sends that crop; with ``crop=False`` the files'
    bytes go as they are on disk."""
    try:
        rgb, depth = job.rgb_path.read_bytes(), job.depth_path.read_bytes()
        targets = [PoseTarget(t.obj_id, t.mask_path.read_bytes()) for t in job.targets]
    except OSError as err:  # a file that may appear later: not journaled, retried by a rerun
        return Outcome(job, error=PoseServiceError(None, "input_error", str(err)), transient=True)
    t0 = time.perf_counter()
    try:
        answer, url = pool.pose(
            rgb=rgb,
            depth=depth,
            K=job.K,
            targets=targets,
            depth_scale_mm=job.depth_scale_mm,
            seed=seed,
            partial=True,
            t_unit="mm",
            request_id=f"batch-{job.scene_id}-{job.im_id}-{new_request_id()[:8]}",
            **(request_options or {}),
        )
    except PoseServiceError as err:
        return Outcome(job, error=err, transient=pool.retry.is_retryable(err), wall_s=time.perf_counter() - t0)
    except ValueError as err:  # the client refused the inputs before sending (e.g. a bad K)
        return Outcome(job, error=PoseServiceError(None, "bad_input", str(err)), wall_s=time.perf_counter() - t0)
    return Outcome(job, answer=answer, url=url, wall_s=time.perf_counter() - t0)


def image_time_s(answer: PoseAnswer, time_source: str) -> float:
    """Returns the image's time for the CSV: the service's total (default) or the client's round trip."""
    if time_source == "server" and "total" in answer.timing_ms:
        return answer.timing_ms["total"] / 1000.0
    return answer.elapsed_s


def _score(r, how: str) -> float:
    c = r.confidence if r.confidence is not None else 0.0
    f = r.fit_score if r.fit_score is not None else 0.0
    return {"confidence": c, "fit": f, "product": c * f}[how]


def csv_rows(job: FrameJob, answer: PoseAnswer, score: str, time_source: str) -> list[str]:
    """Returns the BOP CSV lines of one answer: one per target with a pose."""
    t_s = image_time_s(answer, time_source)
    rows = []
    for r in answer.results:
        if r.ok:
            assert r.R is not None and r.t_m is not None  # an ok result has a pose
            rows.append(format_row(PoseResult(job.scene_id, job.im_id, r.object_id, _score(r, score), r.R, r.t_m, t_s)))
    return rows


def journal_record(o: Outcome, score: str, time_source: str) -> dict:
    """Returns the JSONL record of an answered image (without csv_rows: the journal adds them)."""
    job = o.job
    rec = {
        "scene_id": job.scene_id,
        "im_id": job.im_id,
        "frame": job.frame,
        "status": "ok" if o.answer is not None else "error",
        "url": o.url,
        "targets": [{"obj_id": t.obj_id, "gt_idx": t.gt_idx, "mask": str(t.mask_path)} for t in job.targets],
    }
    if o.answer is not None:
        a = o.answer
        rec.update(
            request_id=a.request_id,
            model_version=a.model_version,
            attempts=a.attempts,
            time_s=image_time_s(a, time_source),
            time_source=time_source,
            score=score,
            latency_ms=round(a.elapsed_s * 1e3, 3),
            wall_ms=round(o.wall_s * 1e3, 3),
            response=a.raw,
            error=None,
        )
    else:
        e = o.failure()
        rec.update(request_id=e.request_id, attempts=e.attempts, response=None, error=e.problem.to_json())
    rec.update(o.extra)
    return rec


# ----------------------------------------------------------------------------- the run
@dataclass
class Stats:
    planned: int = 0
    skipped: int = 0
    images_ok: int = 0
    images_error: int = 0  # permanent, journaled
    images_transient: int = 0  # not journaled: a rerun retries them
    targets_ok: int = 0
    targets_failed: int = 0
    failures: Counter = field(default_factory=Counter)  # error code -> count (images and targets)
    warnings: Counter = field(default_factory=Counter)
    latencies_s: list = field(default_factory=list)
    server_ms: list = field(default_factory=list)
    wall_s: float = 0.0
    notes: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        lat = np.asarray(self.latencies_s) * 1e3
        done = self.images_ok + self.images_error
        return {
            "images": {
                "planned": self.planned,
                "skipped_already_done": self.skipped,
                "estimated": self.images_ok,
                "failed_permanent": self.images_error,
                "failed_transient": self.images_transient,
            },
            "targets": {"estimated": self.targets_ok, "failed": self.targets_failed},
            "failures_by_code": dict(self.failures),
            "warnings_by_code": dict(self.warnings),
            "latency_ms": None
            if not len(lat)
            else {"mean": float(lat.mean()), "p50": float(np.median(lat)), "p95": float(np.percentile(lat, 95))},
            "server_total_ms_mean": float(np.mean(self.server_ms)) if self.server_ms else None,
            "wall_s": self.wall_s,
            "throughput": {
                "images_per_s": done / self.wall_s if self.wall_s > 0 else None,
                "targets_per_s": self.targets_ok / self.wall_s if self.wall_s > 0 else None,
            },
            "notes": self.notes,
        }

    def text(self) -> str:
        j = self.to_json()
        im, tg, lat = j["images"], j["targets"], j["latency_ms"]
        lines = [
            f"images: {im['planned']} planned, {im['skipped_already_done']} already done, "
            f"{im['estimated']} estimated, {im['failed_permanent']} failed (journaled), "
            f"{im['failed_transient']} failed transiently (rerun to retry)",
            f"targets: {tg['estimated']} estimated, {tg['failed']} failed",
        ]
        if self.failures:
            lines.append("failures by code: " + ", ".join(f"{k} {v}" for k, v in self.failures.most_common()))
        if self.warnings:
            lines.append("warnings by code: " + ", ".join(f"{k} {v}" for k, v in self.warnings.most_common()))
        if lat:
            srv = j["server_total_ms_mean"]
            lines.append(
                f"latency: mean {lat['mean']:.1f} ms, p50 {lat['p50']:.1f} ms, p95 {lat['p95']:.1f} ms "
                f"(client round trip){'' if srv is None else f'; service total mean {srv:.1f} ms'}"
            )
        tp = j["throughput"]
        if tp["images_per_s"] is not None:
            lines.append(
                f"throughput: {tp['images_per_s']:.2f} images/s, {tp['targets_per_s']:.2f} targets/s "
                f"over {self.wall_s:.1f} s"
            )
        for k, v in self.notes.items():
            lines.append(f"note: {k}: {v}")
        return "\n".join(lines)


class RateLimiter:
    """Spaces submissions to at most ``rate`` per second (0 = unlimited)."""

    def __init__(self, rate: float, stop: threading.Event):
        self.interval = 1.0 / rate if rate > 0 else 0.0
        self.next = time.monotonic()
        self.stop = stop

    def wait(self) -> None:
        if self.interval:
            now = time.monotonic()
            if self.next > now:
                self.stop.wait(self.next - now)
            self.next = max(self.next, now) + self.interval


@dataclass
class BatchConfig:
    urls: list[str]
    csv_path: Path
    jsonl_path: Path
    api_key: str | None = None
    concurrency: int = 2
    balance: str = "least-busy"
    # a whole dataset is more patient than one interactive call (RetryPolicy's own defaults)
    retry: RetryPolicy = field(
        default_factory=lambda: RetryPolicy(max_attempts=6, backoff_s=0.5, max_backoff_s=10.0, max_retry_after_s=30.0)
    )
    timeout_s: float = 60.0
    max_rate: float = 0.0
    seed: int = 0
    score: str = "confidence"
    time_source: str = "server"
    fsync: bool = True
    rebuild_csv: bool = False
    limit: int | None = None
    progress: bool = True
    overlays_dir: Path | None = None
    overlay_every: int = 0
    overlay_sample: int = 0
    models_dir: Path | None = None
    max_consecutive_failures: int = 5  # images in a row that fail to connect after their retries; 0 = never stop
    crop: bool = True  # send each image cut to its targets' union box + crop_margin_px (PoseClient.pose)
    crop_margin_px: int = DEFAULT_CROP_MARGIN_PX
    depth_format: str = DEFAULT_DEPTH_FORMAT  # how cut depth goes on the wire: raw uint16 .npy or PNG
    rgb_format: str = DEFAULT_RGB_FORMAT  # how cut colour goes on the wire: raw uint8 .npy, PNG or JPEG

    def request_options(self) -> dict:
        """The keywords of ``PoseClient.pose`` these settings give."""
        return {
            "crop": self.crop,
            "crop_margin_px": self.crop_margin_px,
            "depth_format": self.depth_format,
            "rgb_format": self.rgb_format,
        }


def _check_resume(plan: Plan, journal: ResultJournal, stats: Stats) -> None:
    by_key = {j.key: j for j in plan.jobs}
    outside = 0
    for key, rec in journal.done.items():
        job = by_key.get(key)
        if job is None:
            outside += 1
        elif rec.get("frame") not in (None, job.frame):
            raise JournalError(
                f"{journal.jsonl_path}: image {key} was frame {rec.get('frame')!r}, the plan says "
                f"{job.frame!r}: the input changed since that run"
            )
    if outside:
        stats.notes["journaled images outside this plan (kept)"] = outside


def _catalogue(pool: EndpointPool) -> dict[int, ObjectInfo]:
    """Returns object_id -> ObjectInfo from the first endpoint that answers (with the pool's retries)."""
    last: Exception | None = None
    for e in pool.endpoints:
        try:
            with PoseClient(e.url, api_key=pool.api_key, timeout=pool.timeout_s, retry=pool.retry) as c:
                return {o.object_id: o for o in c.objects()}
        except PoseServiceError as err:
            last = err
    if last is None:
        raise ValueError("the endpoint pool has no URLs")
    raise last


def overlay_writer(cfg: BatchConfig, n_jobs: int):
    """Returns (OverlayWriter or None, the plan indices to draw) for --overlays."""
    if cfg.overlays_dir is None:
        return None, set()
    from dclpose.clients.overlays import OverlayWriter, overlay_indices

    if cfg.models_dir is None:
        raise ValueError("--overlays needs --models-dir (or a --dataset with a models folder)")
    return (
        OverlayWriter(cfg.overlays_dir, cfg.models_dir),
        overlay_indices(n_jobs, cfg.overlay_every, cfg.overlay_sample),
    )


def open_journal(cfg: BatchConfig) -> ResultJournal:
    return ResultJournal(cfg.jsonl_path, cfg.csv_path, fsync=cfg.fsync, rebuild_csv=cfg.rebuild_csv)


def jobs_to_run(
    plan: Plan,
    cfg: BatchConfig,
    journal: ResultJournal,
    stats: Stats,
    catalogue: Callable[[], Mapping[int, CatalogueEntry]],
    dropped_note: str,
) -> list:
    """The plan's jobs not yet in the journal (after its repair and the resume check), capped by --limit,
    less the targets the catalogue (asked only when any job is left) cannot serve: see ``drop_unavailable``."""
    if journal.repaired:
        stats.notes["csv repaired from the journal"] = journal.repaired
    _check_resume(plan, journal, stats)
    todo = [j for j in plan.jobs if j.key not in journal.done]
    stats.skipped = len(plan.jobs) - len(todo)
    todo = todo if cfg.limit is None else todo[: cfg.limit]
    return drop_unavailable(todo, catalogue(), stats, dropped_note) if todo else todo


class ServiceUnreachable(RuntimeError):
    """The circuit breaker opened: images in a row could not reach any service URL after their retries."""


class CircuitBreaker:
    """Counts images in a row whose request failed to connect (after the retry policy gave up)."""

    def __init__(self, limit: int):
        self.limit, self.run = limit, 0
        self.last: PoseConnectionError | None = None

    def record(self, o: Outcome) -> bool:
        """Returns True when the limit is reached (limit 0: never)."""
        if o.answer is None and isinstance(o.error, PoseConnectionError):
            self.run, self.last = self.run + 1, o.error
        else:
            self.run = 0
        return self.limit > 0 and self.run >= self.limit


def run_batch(plan: Plan, cfg: BatchConfig, stop: threading.Event | None = None) -> Stats:
    """Runs the plan against the service and returns the statistics (outputs written as it goes)."""
    stop = stop or threading.Event()
    stats = Stats(planned=len(plan.jobs), notes=dict((k, v) for k, v in plan.notes.items() if v))
    pool = EndpointPool(cfg.urls, cfg.api_key, cfg.timeout_s, cfg.retry, cfg.balance, stop)
    overlay, wanted = overlay_writer(cfg, len(plan.jobs))
    t_start = time.monotonic()
    with open_journal(cfg) as journal:
        note = "targets dropped: object unknown to or unavailable on the service"
        todo = jobs_to_run(plan, cfg, journal, stats, lambda: _catalogue(pool), note)
        bar = tqdm(
            total=len(todo), unit="img", desc="pose", disable=not cfg.progress, dynamic_ncols=True, smoothing=0.1
        )
        limiter = RateLimiter(cfg.max_rate, stop)
        breaker, tripped = CircuitBreaker(cfg.max_consecutive_failures), False
        jobs = iter(todo)
        pending: set[Future] = set()
        with ThreadPoolExecutor(max_workers=max(1, cfg.concurrency), thread_name_prefix="pose") as ex:
            try:
                while True:
                    while len(pending) < cfg.concurrency and not stop.is_set():
                        job = next(jobs, None)
                        if job is None:
                            break
                        limiter.wait()
                        if stop.is_set():
                            break
                        pending.add(ex.submit(estimate_frame, job, pool, cfg.seed, cfg.request_options()))
                    if not pending:
                        break
                    done, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                    for fut in done:
                        outcome = fut.result()
                        _record(outcome, journal, stats, cfg, overlay, wanted)
                        if breaker.record(outcome) and not tripped:
                            tripped = True
                            stop.set()  # no new images; those in flight finish and are recorded
                        bar.update(1)
                        bar.set_postfix(
                            targets=stats.targets_ok, failed=stats.images_transient + stats.images_error, refresh=False
                        )
            except BaseException:
                stop.set()  # wakes retry waits, so the requests in flight end soon
                raise
            finally:  # journal what is in flight (bounded by the timeouts); on a clean end nothing is
                for fut in pending:
                    _record(fut.result(), journal, stats, cfg, overlay, wanted)
                    bar.update(1)
                bar.close()
    pool.close()
    stats.wall_s = time.monotonic() - t_start
    if tripped:
        raise ServiceUnreachable(
            f"stopped after {breaker.run} images in a row could not connect to {', '.join(cfg.urls)} "
            f"(each after {cfg.retry.max_attempts} attempts; last: {breaker.last}); "
            f"{stats.images_ok + stats.images_error} images are journaled, rerun the same command to resume"
        )
    return stats


class CatalogueEntry(Protocol):
    """What ``_without`` reads of a catalogue entry: the service's ``ObjectInfo`` or the Ray
    engine's read-only check (``export_catalogue``)."""

    @property
    def available(self) -> bool: ...


def _without(job: FrameJob, catalogue: Mapping[int, CatalogueEntry]) -> FrameJob:
    keep = tuple(t for t in job.targets if t.obj_id in catalogue and catalogue[t.obj_id].available)
    return replace(job, targets=keep)


def drop_unavailable(
    todo: list[FrameJob], catalogue: Mapping[int, CatalogueEntry], stats: Stats, note: str
) -> list[FrameJob]:
    """Drops the targets whose object the catalogue lacks or marks unavailable (counted per object
    in ``stats.notes[note]``), then the jobs left without a target."""
    unknown = Counter(
        t.obj_id for j in todo for t in j.targets if t.obj_id not in catalogue or not catalogue[t.obj_id].available
    )
    if not unknown:
        return todo
    stats.notes[note] = dict(unknown)
    return [j for j in (_without(j, catalogue) for j in todo) if j.targets]


def _record(o: Outcome, journal: ResultJournal, stats: Stats, cfg: BatchConfig, overlay, wanted: set) -> None:
    if o.answer is None and o.transient:
        stats.images_transient += 1
        stats.failures[o.failure().code] += 1
        log.warning("%s: %s (not journaled; a rerun retries it)", o.job.frame, o.error)
        return
    rows = csv_rows(o.job, o.answer, cfg.score, cfg.time_source) if o.answer is not None else []
    journal.append(journal_record(o, cfg.score, cfg.time_source), rows)
    if o.answer is None:
        stats.images_error += 1
        stats.targets_failed += len(o.job.targets)
        stats.failures[o.failure().code] += 1
        log.warning("%s: %s", o.job.frame, o.error)
        return
    stats.images_ok += 1
    stats.latencies_s.append(o.answer.elapsed_s)
    if "total" in o.answer.timing_ms:
        stats.server_ms.append(o.answer.timing_ms["total"])
    for r in o.answer.results:
        if r.ok:
            stats.targets_ok += 1
        else:
            stats.targets_failed += 1
            stats.failures[r.error.code if r.error else "no_pose"] += 1
        stats.warnings.update(w.code for w in r.warnings)
    if overlay is not None and o.job.index in wanted:
        try:
            overlay.draw(o.job, o.answer.results)
        except (OSError, ValueError) as err:
            log.warning("%s: no overlay: %s", o.job.frame, err)


# ----------------------------------------------------------------------------- CLI
def _ids(s: str) -> list[int]:
    return [int(x) for x in s.split(",") if x.strip()]


class _Help(argparse.RawDescriptionHelpFormatter):
    """Shows a default only where it says something (not None / False, not already in the help)."""

    def _get_help_string(self, action):
        text = action.help or ""
        d = action.default
        if (
            "default" not in text
            and action.option_strings
            and d is not None
            and not isinstance(d, bool)
            and d != argparse.SUPPRESS
            and d != 0
        ):
            text += " (default: %(default)s)"
        return text


def build_parser() -> argparse.ArgumentParser:
    d = BatchConfig(urls=[], csv_path=Path("-"), jsonl_path=Path("-"))  # the defaults, written once there
    ap = argparse.ArgumentParser(prog="python -m dclpose.clients.batch", description=__doc__, formatter_class=_Help)
    src = ap.add_argument_group("input (a BOP split, optionally with --mask-dir; or --frames)")
    src.add_argument("--dataset", type=Path, help="BOP dataset root (holds models/ and the split folder)")
    src.add_argument("--split", default="test", help="split folder under --dataset")
    src.add_argument("--scenes", type=_ids, default=None, help="comma-separated scene ids (default: all)")
    src.add_argument("--obj-ids", type=_ids, default=None, help="comma-separated object ids (default: all)")
    src.add_argument(
        "--targets-file",
        type=Path,
        default=None,
        help="restrict to the images and objects of a BOP targets file (test_targets_bop19.json)",
    )
    src.add_argument("--bop19-targets", action="store_true", help="use DATASET/test_targets_bop19.json")
    add_visibility_options(
        src,
        None,
        None,
        f"skip ground-truth instances less visible than this (default {MIN_VISIB_FRACT}, as clients.evaluate; "
        "scene_gt_info.json or the masks)",
        f"and those with fewer visible pixels (default {MIN_PX_VISIB}, as clients.evaluate)",
    )
    src.add_argument(
        "--all-targets", action="store_true", help="send every ground-truth instance, however little of it is visible"
    )
    src.add_argument(
        "--mask-dir",
        type=Path,
        default=None,
        help="masks from a segmenter instead of the split's mask_visib (naming: --mask-naming)",
    )
    src.add_argument(
        "--mask-naming",
        choices=MASK_NAMINGS,
        default="auto",
        help="bop: <scene>/mask_visib/<im>_<gt_idx>.png; obj: <scene>/<im>_<obj_id>_<k>.png; "
        "auto: bop if mask_visib folders exist",
    )
    src.add_argument(
        "--frames",
        type=Path,
        default=None,
        help="a plain folder: rgb/<stem>.png, depth/<stem>.png|.npy, masks/<stem>_<obj_id>_<k>.png, camera.json",
    )
    src.add_argument("--scene-id", type=int, default=0, help="scene_id written for --frames")

    svc = ap.add_argument_group("service")
    svc.add_argument(
        "--url",
        action="append",
        default=None,
        help="service URL; repeat for several instances (default $POSE_URL or http://127.0.0.1:8080)",
    )
    svc.add_argument("--balance", choices=STRATEGIES, default=d.balance, help="how requests spread over --url")
    svc.add_argument("--api-key", default=None, help="API key (default $POSE_API_KEY); sent as Authorization: Bearer")
    svc.add_argument("--concurrency", type=int, default=d.concurrency, help="requests in flight at once")
    svc.add_argument("--max-rate", type=float, default=d.max_rate, help="most images per second (0 = no limit)")
    svc.add_argument("--timeout", type=float, default=d.timeout_s, help="seconds per HTTP attempt")
    svc.add_argument(
        "--max-attempts", type=int, default=d.retry.max_attempts, help="HTTP attempts per image (first one included)"
    )
    svc.add_argument(
        "--max-consecutive-failures",
        type=int,
        default=d.max_consecutive_failures,
        metavar="N",
        help="stop (exit 1, resumable) after N images in a row fail to connect; 0 = never stop",
    )
    svc.add_argument("--backoff", type=float, default=d.retry.backoff_s, help="base of the exponential backoff, s")
    svc.add_argument("--max-backoff", type=float, default=d.retry.max_backoff_s, help="cap of one backoff wait, s")
    svc.add_argument("--max-retry-after", type=float, default=d.retry.max_retry_after_s, help="cap of a Retry-After, s")
    svc.add_argument("--seed", type=int, default=d.seed, help="the service's point-sampling seed")
    svc.add_argument(
        "--no-crop",
        dest="crop",
        action="store_false",
        help="send the files whole instead of cut to the targets' union box + --crop-margin (the answer is "
        "the same; cropping saves upload and the service's decoding, at the client's decoding cost)",
    )
    svc.add_argument(
        "--crop-margin",
        dest="crop_margin_px",
        type=int,
        default=d.crop_margin_px,
        help="pixels around the targets' union box when cropping",
    )
    svc.add_argument(
        "--depth-format",
        choices=DEPTH_FORMATS,
        default=d.depth_format,
        help="how cropped depth is sent: raw uint16 .npy (nothing to decode) or 16-bit PNG (fewer bytes)",
    )
    svc.add_argument(
        "--rgb-format",
        choices=RGB_FORMATS,
        default=d.rgb_format,
        help="how cropped colour is sent: raw uint8 .npy (nothing to decode), PNG (fewer bytes: slow links) or JPEG",
    )

    out = ap.add_argument_group("output")
    out.add_argument("--out", type=Path, default=None, help="folder for results.csv and results.jsonl")
    out.add_argument("--csv", type=Path, default=None, help="BOP results CSV (default OUT/results.csv)")
    out.add_argument("--jsonl", type=Path, default=None, help="JSONL journal (default OUT/results.jsonl)")
    out.add_argument(
        "--score",
        choices=SCORES,
        default=d.score,
        help="the CSV score: the network's confidence, the fit score, or their product",
    )
    out.add_argument(
        "--time-source",
        choices=TIME_SOURCES,
        default=d.time_source,
        help="the CSV time: the service's total per image, or the client's round trip",
    )
    out.add_argument(
        "--no-fsync",
        dest="fsync",
        action="store_false",
        help="flush but do not fsync per image (faster; a power cut may lose the last images)",
    )
    out.add_argument(
        "--rebuild-csv", action="store_true", help="replace a CSV that does not match the journal by the journal's rows"
    )
    out.add_argument("--summary-json", type=Path, default=None, help="also write the summary as JSON")
    out.add_argument(
        "--overlays",
        type=Path,
        default=None,
        help="folder for overlay PNGs (estimates magenta, ground truth green); without "
        "--overlay-every / --overlay-sample: 10 evenly spaced frames",
    )
    out.add_argument("--overlay-every", type=int, default=d.overlay_every, help="draw every K-th frame (0 = none)")
    out.add_argument("--overlay-sample", type=int, default=d.overlay_sample, help="draw N evenly spaced frames")
    out.add_argument(
        "--models-dir",
        type=Path,
        default=None,
        help="BOP models folder for overlays and --evaluate (default DATASET/models)",
    )
    out.add_argument(
        "--evaluate",
        action="store_true",
        help="after the run, print the metrics table against the ground truth (clients.evaluate)",
    )
    out.add_argument(
        "--eval-min-visib-fract",
        type=float,
        default=None,
        help="--evaluate: ground-truth instances less visible than this are not scored (default: the run's filter)",
    )

    eng = ap.add_argument_group(
        "engine (--engine ray: the same preprocessing and onnxruntime inference in Ray "
        "Data workers, no service; needs the ray extra; see clients/ray_engine.py)"
    )
    eng.add_argument(
        "--engine",
        choices=ENGINES,
        default="http",
        help="http: send every image to the service (--url); ray: run the model itself on a "
        "Ray cluster (--model-dir) (default: http)",
    )
    eng.add_argument(
        "--model-dir",
        type=Path,
        default=None,
        help="--engine ray: the exported artefact folder (manifest.json, *.onnx, features/), at the "
        "same path on every node",
    )
    eng.add_argument(
        "--ray-address",
        default=None,
        help="--engine ray: the cluster to join: 'auto' (the one this machine belongs to) or the "
        "head's HOST:PORT; default: start a local Ray instance for this run",
    )
    eng.add_argument(
        "--ray-workers",
        type=int,
        default=None,
        help="--engine ray: worker actors, each with its own onnxruntime session (default: the "
        "cluster's CPUs / --ray-threads)",
    )
    eng.add_argument("--ray-batch-size", type=int, default=4, help="--engine ray: frames per map_batches call")
    eng.add_argument(
        "--ray-threads", type=int, default=1, help="--engine ray: onnxruntime threads (and CPUs reserved) per worker"
    )

    run = ap.add_argument_group("run")
    run.add_argument(
        "--limit",
        type=int,
        default=None,
        help="estimate at most N images this run (0: only check and repair the outputs)",
    )
    run.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar (tqdm, on stderr)")
    run.add_argument("--log-level", default="WARNING")
    return ap


def target_filter_from_args(args) -> TargetFilter:
    """The instances that count (``TargetFilter``): the defaults unless --min-visib-fract,
    --min-px-visib or --all-targets say otherwise."""
    if args.all_targets:
        if args.min_visib_fract is not None or args.min_px_visib is not None:
            raise ValueError("--all-targets excludes --min-visib-fract and --min-px-visib")
        return TargetFilter.everything()
    return TargetFilter(
        MIN_VISIB_FRACT if args.min_visib_fract is None else args.min_visib_fract,
        MIN_PX_VISIB if args.min_px_visib is None else args.min_px_visib,
    )


def _explicit_filter(args) -> bool:
    return args.min_visib_fract is not None or args.min_px_visib is not None


def make_plan(args) -> Plan:
    if args.frames is not None:
        if args.dataset is not None or args.mask_dir is not None:
            raise ValueError("--frames excludes --dataset and --mask-dir")
        if _explicit_filter(args):
            raise ValueError("--min-visib-fract / --min-px-visib need ground-truth instances; --frames has none")
        return frames_plan(args.frames, args.scene_id)
    if args.dataset is None:
        raise ValueError("give --dataset (a BOP split) or --frames")
    targets = args.targets_file
    if args.bop19_targets:
        targets = args.dataset / "test_targets_bop19.json"
    flt = target_filter_from_args(args)
    if args.mask_dir is not None:
        # obj naming has no ground truth: a filter the user asked for is an error there, the default is not
        given = flt if (_explicit_filter(args) or args.all_targets) else None
        return mask_dir_plan(
            args.dataset, args.split, args.mask_dir, args.mask_naming, targets, given, args.obj_ids, args.scenes
        )
    return bop_plan(args.dataset, args.split, targets, flt, args.obj_ids, args.scenes)


#: the BatchConfig fields that take the value of the command-line option of the same name
_SAME_NAME_OPTIONS = (
    "concurrency",
    "balance",
    "max_rate",
    "seed",
    "score",
    "time_source",
    "fsync",
    "rebuild_csv",
    "limit",
    "progress",
    "overlay_every",
    "overlay_sample",
    "crop",
    "crop_margin_px",
    "depth_format",
    "rgb_format",
    "max_consecutive_failures",
)

#: the RetryPolicy fields and the command-line options that give them
_RETRY_OPTIONS = {
    "max_attempts": "max_attempts",
    "backoff_s": "backoff",
    "max_backoff_s": "max_backoff",
    "max_retry_after_s": "max_retry_after",
}


def config_from_args(args) -> BatchConfig:
    if args.out is None and (args.csv is None or args.jsonl is None):
        raise ValueError("give --out, or both --csv and --jsonl")
    if args.concurrency < 1:
        raise ValueError("--concurrency must be >= 1")
    urls = args.url or [os.environ.get("POSE_URL", "http://127.0.0.1:8080")]
    models = args.models_dir
    if models is None and args.dataset is not None and (args.dataset / "models").is_dir():
        models = args.dataset / "models"
    if args.overlays is not None and not (args.overlay_every or args.overlay_sample):
        args.overlay_sample = 10
    return BatchConfig(
        urls=urls,
        csv_path=args.csv or args.out / "results.csv",
        jsonl_path=args.jsonl or args.out / "results.jsonl",
        api_key=args.api_key or os.environ.get("POSE_API_KEY") or None,
        retry=RetryPolicy(**{name: getattr(args, option) for name, option in _RETRY_OPTIONS.items()}),
        timeout_s=args.timeout,
        overlays_dir=args.overlays,
        models_dir=models,
        **{name: getattr(args, name) for name in _SAME_NAME_OPTIONS},
    )


def _install_stop_handlers(stop: threading.Event) -> dict:
    def handler(signum, frame):
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()
        print(f"\n{signal.Signals(signum).name}: finishing the requests in flight (again to abort)", file=sys.stderr)

    old = {}
    if threading.current_thread() is threading.main_thread():
        for s in (signal.SIGINT, signal.SIGTERM):
            old[s] = signal.signal(s, handler)
    return old


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(levelname)s %(name)s: %(message)s")
    rcfg = None
    try:
        plan = make_plan(args)
        cfg = config_from_args(args)
        if args.engine == "ray":  # clients/ray_engine.py imports ray only when it runs
            from dclpose.clients.ray_engine import ray_config_from_args

            rcfg = ray_config_from_args(args)
        elif args.model_dir is not None:
            raise ValueError("--model-dir is for --engine ray (the http engine asks the service)")
    except (ValueError, FileNotFoundError, KeyError) as err:  # bad inputs: one line, no traceback
        print(f"error: {error_text(err)}", file=sys.stderr)
        return 2
    stop = threading.Event()
    old = _install_stop_handlers(stop)
    interrupted = False
    try:
        if rcfg is not None:
            from dclpose.clients.ray_engine import run_ray_batch

            stats = run_ray_batch(plan, cfg, rcfg, stop)
        else:
            stats = run_batch(plan, cfg, stop)
        interrupted = stop.is_set()  # only the signal handler sets it
    except (JournalError, ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except ServiceUnreachable as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    except PoseServiceError as err:
        print(f"error: the service did not answer the catalogue request: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("aborted; the outputs are valid up to the last journaled image (rerun to continue)", file=sys.stderr)
        return 130
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    print(stats.text())
    summary = stats.to_json()
    summary.update(csv=str(cfg.csv_path), jsonl=str(cfg.jsonl_path), source=plan.source)
    if args.evaluate:
        if not plan.has_gt or args.dataset is None:
            print("--evaluate: no ground truth in this input", file=sys.stderr)
        else:
            from dclpose.clients.evaluate import run_evaluation

            flt = target_filter_from_args(args)
            if args.eval_min_visib_fract is not None:
                flt = TargetFilter(args.eval_min_visib_fract, flt.min_px_visib)
            try:
                n_points = _service_n_points(cfg) if rcfg is None else _manifest_n_points(rcfg.model_dir)
                targets = args.dataset / "test_targets_bop19.json" if args.bop19_targets else args.targets_file
                ev, text = run_evaluation(
                    args.dataset,
                    args.split,
                    cfg.csv_path,
                    cfg.models_dir,
                    n_points,
                    targets,
                    flt.min_visib_fract,
                    args.obj_ids,
                    flt.min_px_visib,
                    cfg.jsonl_path,
                )
            except (ValueError, FileNotFoundError, KeyError) as err:
                print(f"error: --evaluate: {error_text(err)}", file=sys.stderr)
                return 2
            print()
            print(text, end="")
            summary["evaluation"] = {**ev.counts_json(), "n_model_points": n_points}
    if args.summary_json is not None:
        args.summary_json.parent.mkdir(parents=True, exist_ok=True)
        args.summary_json.write_text(json.dumps(summary, indent=2))
    if interrupted:
        return 130
    return 1 if stats.images_transient or stats.images_error else 0


def error_text(err: BaseException) -> str:
    """The one-line message of an input error (a KeyError's without the quotes repr adds)."""
    text = str(err.args[0]) if isinstance(err, KeyError) and err.args else str(err)
    return " ".join(text.split())


def _manifest_n_points(model_dir) -> int:
    """Returns the model's N_Y points from its artefact folder (the ray engine's --evaluate)."""
    from dclpose.core.artifacts import read_manifest

    return read_manifest(model_dir).n_model


def _service_n_points(cfg: BatchConfig) -> int:
    """Returns the model's N_Y points, as the service reports them (so --evaluate matches model.evaluate)."""
    from dclpose.clients.evaluate import DEFAULT_N_POINTS

    try:
        with PoseClient(cfg.urls[0], api_key=cfg.api_key, timeout=cfg.timeout_s, retry=cfg.retry) as c:
            objs = [o for o in c.objects() if o.source == "export"]
        return objs[0].n_points if objs else DEFAULT_N_POINTS
    except PoseServiceError:
        return DEFAULT_N_POINTS


if __name__ == "__main__":
    sys.exit(main())
