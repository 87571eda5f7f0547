"""The batch CLI's Ray engine: the service's preprocessing and onnxruntime inference inside Ray Data
``map_batches`` workers, no HTTP (``python -m dclpose.clients.batch --engine ray --model-dir DIR ...``).

Same inputs, same math, same outputs as ``--engine http``:

- the plan comes from ``dclpose.clients.sources`` and the resume logic from ``dclpose.clients.batch`` /
  ``dclpose.clients.journal`` (images already in the journal are skipped, a half-written journal line
  is dropped, missing CSV rows are restored, nothing is duplicated);
- each worker reads the files' bytes (what the HTTP client sends), checks the frame spec with the
  API's own model (``dclpose.api.models.FrameSpec``) and runs the runtime the service runs
  (``dclpose.runtime``): the same checks and decoding (``PoseRuntime.decode``), then
  ``PoseRuntime.estimate_frame`` (preprocessing, the pose graph with the cached object features,
  de-normalisation, the ICP refinement, fit score, warnings), opened by
  ``dclpose.runtime.loading.open_model`` under the same defaults (``RuntimeConfig``, the driver's
  ``POSE_*`` variables). The answer body has the service's ``PoseResponse`` shape, so
  ``dclpose.clients.batch`` turns it into the same CSV rows and journal records. The ICP follows
  ``POSE_ICP`` in the driver's environment (the runtime's default, ``on``, without it), with each
  object's ICP model built once per worker from the mesh in ``<model-dir>/models`` (the copy the
  export writes and the service reads by default), else from its cached points, as the service does.

What differs from the HTTP path, in the journal (``results.jsonl``): ``url`` is null and
``engine`` is ``"ray"`` (HTTP records have no ``engine`` key); ``worker`` names the worker
(``node_ip:pid``); ``attempts`` is 1; ``latency_ms`` and ``wall_ms`` are the image's time in its
worker (reading the files included) instead of an HTTP round trip; ``request_id`` is made by the
worker (``ray-<scene>-<im>-<hex>``); ``response.timing_ms`` has the service's keys
``decode, preprocess, inference, postprocess, total`` plus ``read`` (the file reads, outside
``total``) and no ``queue``. The CSV's ``time`` (``--time-source server``) is that ``total``.
Only the artefact folder's exported objects are known (no onboarded ones); an object whose cached
features do not verify against the folder's encoder, sampling and (with ``--models-dir``) mesh
is dropped with a note, where the service would rebuild its features.

On a cluster (``--ray-address auto``) every node needs dclpose installed (same version) and the
dataset, the masks and ``--model-dir`` at the same paths (a shared filesystem): the workers read
the files themselves, the driver only sends paths and writes the outputs. Results are journaled
as they stream back; a kill loses only the images in flight (a rerun does them).

Ray is imported only inside functions: ``clients`` stays importable without it.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import signal
import threading
import time
import traceback
import uuid
from dataclasses import dataclass, replace
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
from tqdm import tqdm

from dclpose.clients.batch import BatchConfig, Outcome, Stats, _record, jobs_to_run, open_journal, overlay_writer
from dclpose.clients.client import PoseAnswer, PoseServiceError
from dclpose.clients.sources import FrameJob, Plan
from dclpose.core.artifacts import read_manifest, verify_files
from dclpose.core.bop.models import model_path
from dclpose.core.feature_cache import FeatureCache

log = logging.getLogger("dclpose.clients.ray_engine")

INSTANCE = "dclpose.clients.ray_engine"  # the `instance` of per-target problem documents
MAX_BLOCKS = 10_000


class RayUnavailable(ValueError):
    """Ray is not installed (the CLI answers exit code 2)."""


def import_ray():
    """Returns the ray module (with ray.data); RayUnavailable with the install line if missing."""
    try:
        import ray
        import ray.data  # noqa: F401
    except ImportError as err:
        raise RayUnavailable(f"--engine ray needs Ray ({err}): pip install 'dclpose[ray]'") from None
    return ray


@dataclass
class RayConfig:
    model_dir: Path
    address: str | None = None  # None: start a local instance; "auto": join the running cluster
    workers: int | None = None  # actors; None: the cluster's CPUs // threads
    batch_size: int = 4  # frames per map_batches call
    threads: int = 1  # intra-op threads of the graphs (and CPUs reserved) per worker
    precision: str | None = None  # pose graph precision; None: the driver's POSE_PRECISION or the default


def ray_config_from_args(args) -> RayConfig:
    """Returns the Ray settings of the parsed CLI arguments (ValueError for bad ones)."""
    if args.model_dir is None:
        raise ValueError("--engine ray needs --model-dir (the exported artefact folder)")
    if args.url:
        raise ValueError("--url is for --engine http; the ray engine runs the model itself (--model-dir)")
    if args.ray_workers is not None and args.ray_workers < 1:
        raise ValueError("--ray-workers must be >= 1")
    if args.ray_batch_size < 1 or args.ray_threads < 1:
        raise ValueError("--ray-batch-size and --ray-threads must be >= 1")
    read_manifest(args.model_dir)  # ArtifactError (a ValueError) now, not in every worker
    icp_mode()  # a bad POSE_ICP now, too
    import_ray()  # RayUnavailable now, before any output is opened
    return RayConfig(Path(args.model_dir), args.ray_address, args.ray_workers, args.ray_batch_size, args.ray_threads)


# ----------------------------------------------------------------------------- one frame, in a worker
def job_row(job: FrameJob) -> dict:
    """Returns what a worker needs of one frame: absolute paths (a worker's working directory is not
    the driver's), K, depth scale and targets (JSON-able)."""
    return {
        "scene_id": job.scene_id,
        "im_id": job.im_id,
        "frame": job.frame,
        "rgb": os.path.abspath(job.rgb_path),
        "depth": os.path.abspath(job.depth_path),
        "K": np.asarray(job.K, np.float64).reshape(-1).tolist(),
        "depth_scale_mm": job.depth_scale_mm,
        "targets": [[int(t.obj_id), os.path.abspath(t.mask_path)] for t in job.targets],
    }


def _error(
    code: str, detail: str, request_id: str | None = None, field: str | None = None, transient: bool = False
) -> dict:
    """A worker's failure: no HTTP, so no status."""
    return {
        "error": {"status": None, "code": code, "detail": detail, "request_id": request_id, "field": field},
        "transient": transient,
    }


class PoseWorkerState:
    """One worker's runtime (``dclpose.runtime``: the network and object catalogue, opened as the
    service opens them, under the service's defaults)."""

    def __init__(
        self, model_dir, threads: int = 1, precision: str | None = None, seed: int = 0, icp: str | None = None
    ):
        from dclpose.runtime.config import IcpConfig, RuntimeSettings
        from dclpose.runtime.estimator import PoseRuntime
        from dclpose.runtime.loading import open_model

        base = RuntimeSettings(_env_file=None).runtime_config()  # the driver's POSE_* and the defaults
        config = replace(
            base,
            session=replace(base.session, threads=threads, precision=precision or base.session.precision),
            icp=IcpConfig(icp_mode(icp)),
        )
        # No models folder: features are verified (encoder, sampling, checksum), never rebuilt on a worker;
        # the folder's copy of the meshes is read for the ICP models only.
        opened = open_model(Path(model_dir), config, icp_models_dir=Path(model_dir) / "models")
        self.runtime = PoseRuntime(opened.network, opened.catalog, config)
        self.runtime.warm_icp()  # once per object and worker, as the service does at load
        self.seed = int(seed)
        opened.network.warm_up((1,))

    def estimate(self, row: dict) -> dict:
        """Returns {"body": PoseResponse-shaped dict} or {"error": ..., "transient": bool}, plus wall_s."""
        from pydantic import ValidationError

        from dclpose.api.models import FrameSpec
        from dclpose.runtime.errors import PoseError
        from dclpose.runtime.estimator import TargetFailure
        from dclpose.runtime.frames import NPY_MAGIC, validation_problem

        t_start = time.perf_counter()
        rid = f"ray-{row['scene_id']}-{row['im_id']}-{uuid.uuid4().hex[:8]}"
        try:  # the files' bytes, as the HTTP client sends them
            rgb, depth = Path(row["rgb"]).read_bytes(), Path(row["depth"]).read_bytes()
            masks = {f"mask_{i}": Path(m).read_bytes() for i, (_, m) in enumerate(row["targets"])}
        except OSError as err:  # may appear later: not journaled, a rerun retries it
            return {
                **_error("input_error", str(err), rid, transient=True),
                "wall_s": time.perf_counter() - t_start,
            }
        t_read = time.perf_counter()
        npy = depth.startswith(NPY_MAGIC)
        spec_json: dict[str, Any] = {
            "K": [float(x) for x in row["K"]],
            "depth_unit": "m" if npy else "scaled",
            "targets": [{"object_id": int(o), "mask": f"mask_{i}"} for i, (o, _) in enumerate(row["targets"])],
            "options": {"t_unit": "mm", "seed": self.seed, "partial": True},
        }
        if not npy:
            spec_json["depth_scale_mm"] = float(row["depth_scale_mm"])
        try:  # the frame spec the HTTP client sends, checked by the same model
            spec = FrameSpec.model_validate(spec_json)
        except ValidationError as err:
            e = validation_problem(err)
            return {**_error(e.kind, e.detail, rid, e.field), "wall_s": time.perf_counter() - t_start}
        try:  # ... run as the service runs it (the runtime's checks, decoding and estimate_frame)
            self.runtime.check_targets(spec)
            t0 = time.perf_counter()
            frame = self.runtime.decode(spec, rgb, depth, masks)
            t1 = time.perf_counter()
            res = self.runtime.estimate_frame(frame)
            t4 = time.perf_counter()
        except PoseError as err:  # what the service answers with an error for the whole frame
            return {**_error(err.kind, err.detail, rid, err.field), "wall_s": time.perf_counter() - t_start}
        results = []
        for i, r in enumerate(res.results):
            if isinstance(r, TargetFailure):
                t = spec.targets[i]
                results.append(
                    {
                        "object_id": t.object_id,
                        "mask": t.mask,
                        "t_unit": spec.options.t_unit,
                        "error": {**r.error.to_dict(), "instance": INSTANCE, "request_id": rid},
                    }
                )
            else:
                results.append(r)
        timing = {
            "read": (t_read - t_start) * 1e3,
            "decode": (t1 - t0) * 1e3,
            **res.timing_ms,
            "total": (t4 - t0) * 1e3,
        }
        body = {
            "request_id": rid,
            "model_version": self.runtime.model_version,
            "results": results,
            "timing_ms": {k: round(v, 3) for k, v in timing.items()},
        }
        return {"body": body, "wall_s": time.perf_counter() - t_start}


def icp_mode(mode: str | None = None) -> str:
    """Returns the ICP mode: the given one, else POSE_ICP from the environment, else the runtime's default."""
    from dclpose.runtime.config import ICP_MODES, RuntimeConfig

    mode = mode or os.environ.get("POSE_ICP") or RuntimeConfig().icp.mode
    if mode not in ICP_MODES:
        raise ValueError(f"POSE_ICP must be one of {', '.join(ICP_MODES)}, got {mode!r}")
    return mode


class PoseWorker:
    """The map_batches callable: one PoseWorkerState per actor, one JSON answer per frame."""

    def __init__(self, model_dir: str, threads: int, precision: str | None, seed: int, icp: str | None = None):
        import ray

        self.state = PoseWorkerState(model_dir, threads, precision, seed, icp)
        self.name = f"{ray.util.get_node_ip_address()}:{os.getpid()}"

    def __call__(self, batch: dict) -> dict:
        out = []
        for row in batch["job"]:
            row = json.loads(str(row))
            try:
                res = self.state.estimate(row)
            except Exception as err:  # a bug or a resource problem: not journaled, a rerun retries it
                log.error("%s: %s", row.get("frame"), traceback.format_exc())
                res = {**_error("worker_error", f"{type(err).__name__}: {err}", transient=True), "wall_s": 0.0}
            res["worker"] = self.name
            out.append(json.dumps(res, separators=(",", ":")))
        return {"index": np.asarray(batch["index"], np.int64), "result": np.asarray(out, dtype=object)}


# ----------------------------------------------------------------------------- the driver
def outcome_of(job: FrameJob, res: dict) -> Outcome:
    """Returns the batch Outcome of one worker answer (journal extras: engine, worker)."""
    extra = {"engine": "ray", "worker": res.get("worker")}
    if "body" in res:
        wall = float(res.get("wall_s", 0.0))
        answer = PoseAnswer.from_json(res["body"], attempts=1, elapsed_s=wall)
        return Outcome(job, answer=answer, url=None, wall_s=wall, extra=extra)
    e = res["error"]
    err = PoseServiceError(e.get("status"), e["code"], e.get("detail") or "", e.get("request_id"), e.get("field"))
    return Outcome(
        job, error=err, transient=bool(res.get("transient")), wall_s=float(res.get("wall_s", 0.0)), extra=extra
    )


def export_catalogue(model_dir, models_dir=None) -> dict[int, SimpleNamespace]:
    """Returns obj_id -> (available, status) of the artefact folder's objects, checked read-only
    (against their meshes when models_dir has them)."""
    manifest = read_manifest(model_dir)
    cache = FeatureCache(
        manifest.path(manifest.features_dir), manifest.encoder_sha256, None, manifest.n_model, manifest.sampling_seed
    )
    out = {}
    for obj_id in sorted(manifest.objects):
        mesh = None
        if models_dir is not None and model_path(models_dir, obj_id).is_file():
            mesh = model_path(models_dir, obj_id)
        status = cache.status(obj_id, mesh)
        out[obj_id] = SimpleNamespace(available=status == "ok", status=status)
    return out


def _start_ray(ray, rcfg: RayConfig) -> bool:
    """Connects to (or starts) Ray; returns whether this call started it (and must shut it down)."""
    if ray.is_initialized():
        return False
    kw = dict(include_dashboard=False, logging_level=logging.WARNING, configure_logging=True)
    if rcfg.address is None and rcfg.workers is not None:
        kw["num_cpus"] = rcfg.workers * rcfg.threads
    keep = {}
    if threading.current_thread() is threading.main_thread():  # ray.init may install its own handlers
        keep = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    ray.init(address=rcfg.address, **kw)
    for s, h in keep.items():
        signal.signal(s, h)
    return True


def _n_workers(ray, rcfg: RayConfig) -> int:
    if rcfg.workers is not None:
        return rcfg.workers
    cpus = int(ray.cluster_resources().get("CPU", 1))
    return max(1, cpus // rcfg.threads)


def run_ray_batch(plan: Plan, cfg: BatchConfig, rcfg: RayConfig, stop: threading.Event | None = None) -> Stats:
    """Runs the plan on Ray workers and returns the statistics (outputs written as results stream back)."""
    ray = import_ray()
    stop = stop or threading.Event()
    stats = Stats(planned=len(plan.jobs), notes=dict((k, v) for k, v in plan.notes.items() if v))
    stats.notes["engine"] = "ray (latency = each image's time in its worker, file reads included; no HTTP)"
    manifest = read_manifest(rcfg.model_dir)
    verify_files(manifest)
    overlay, wanted = overlay_writer(cfg, len(plan.jobs))
    t_start = time.monotonic()
    with open_journal(cfg) as journal:
        note = "targets dropped: object not in the model folder or its features do not verify"
        todo = jobs_to_run(plan, cfg, journal, stats, lambda: export_catalogue(rcfg.model_dir, cfg.models_dir), note)
        if todo and not stop.is_set():
            _stream(ray, todo, cfg, rcfg, journal, stats, overlay, wanted, stop)
    stats.wall_s = time.monotonic() - t_start
    return stats


def _stream(
    ray,
    todo: list[FrameJob],
    cfg: BatchConfig,
    rcfg: RayConfig,
    journal,
    stats: Stats,
    overlay,
    wanted: set,
    stop: threading.Event,
) -> None:
    owned = _start_ray(ray, rcfg)
    try:
        ctx = ray.data.DataContext.get_current()
        ctx.enable_progress_bars = False  # the CLI's own bar ...
        from ray.util.debug import log_once

        log_once("ray_data_progress_manager_disabled")  # ... without Ray Data's warning that they are off
        logging.getLogger("ray.data").setLevel(max(logging.WARNING, logging.getLogger().level))
        workers = _n_workers(ray, rcfg)
        stats.notes["ray workers"] = workers
        by_index = {j.index: j for j in todo}
        items = [{"index": j.index, "job": json.dumps(job_row(j))} for j in todo]
        blocks = max(1, min(MAX_BLOCKS, math.ceil(len(items) / rcfg.batch_size)))
        ds = ray.data.from_items(items, override_num_blocks=blocks).map_batches(
            PoseWorker,
            fn_constructor_kwargs={
                "model_dir": os.path.abspath(rcfg.model_dir),
                "threads": rcfg.threads,
                "precision": rcfg.precision,
                "seed": cfg.seed,
                "icp": icp_mode(),
            },
            compute=ray.data.ActorPoolStrategy(size=workers),
            batch_size=rcfg.batch_size,
            num_cpus=rcfg.threads,
            batch_format="numpy",
        )
        bar = tqdm(
            total=len(todo), unit="img", desc="pose (ray)", disable=not cfg.progress, dynamic_ncols=True, smoothing=0.1
        )
        rows = iter(ds.iter_rows())
        done = 0
        try:
            for r in rows:
                job = by_index[int(r["index"])]
                _record(outcome_of(job, json.loads(str(r["result"]))), journal, stats, cfg, overlay, wanted)
                done += 1
                bar.update(1)
                bar.set_postfix(
                    targets=stats.targets_ok, failed=stats.images_transient + stats.images_error, refresh=False
                )
                if stop.is_set():  # SIGINT/SIGTERM: what is journaled stays; the images in flight are redone
                    break
        except ray.exceptions.RayError as err:  # e.g. a worker that cannot load the model, a lost node
            lines = [ln.strip() for ln in re.sub(r"\x1b\[[0-9;]*m", "", str(err)).splitlines() if ln.strip()]
            log.error("the Ray run stopped after %d of %d images: %s", done, len(todo), err)
            stats.images_transient += len(todo) - done  # not journaled: a rerun does them
            stats.failures["ray_error"] += len(todo) - done
            # the last line of a remote traceback names the root cause
            stats.notes["ray error"] = f"{type(err).__name__}: {(lines[-1] if lines else '')[:300]}"
        finally:
            close = getattr(rows, "close", None)
            if close is not None:
                close()
            bar.close()
    finally:
        if owned:
            ray.shutdown()
