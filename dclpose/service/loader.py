"""Builds the service's Engine from its settings: the runtime opens the artefact folder
(``dclpose.runtime.loading.open_model``: verify, sessions, feature caches, onboarded objects), then
the graphs are warmed up at the batch sizes the service will run and the ICP models are built.

Called once per process from the lifespan (after any fork).
"""

from __future__ import annotations

import logging
import time

from dclpose.core.artifacts import ArtifactError
from dclpose.runtime.loading import open_model
from dclpose.runtime.sessions import cpu_summary
from dclpose.service.engine import Engine, EngineConfig
from dclpose.service.metrics import Metrics
from dclpose.service.settings import Settings

log = logging.getLogger(__name__)


def engine_config(settings: Settings) -> EngineConfig:
    """Returns the Engine's configuration: the runtime's (``Settings.runtime_config``) and the
    service's scheduling knobs."""
    rc = settings.runtime_config()
    return EngineConfig(
        max_batch=settings.max_batch,
        max_queue_delay_ms=settings.max_queue_delay_ms,
        queue_limit=settings.queue_limit,
        memory_pool_bytes=int(settings.memory_pool_mb * 2**20),
        memory_wait_s=settings.memory_wait_s,
        max_concurrent_onboarding=settings.max_concurrent_onboarding,
        max_image_pixels=rc.max_image_pixels,
        max_targets=rc.max_targets,
        max_decoded_bytes=rc.max_decoded_bytes,
        limits=rc.limits,
        icp=rc.icp,
        hypotheses=rc.hypotheses,
        session=rc.session,
        blas_threads=rc.blas_threads,
    )


def load_engine(settings: Settings, metrics: Metrics | None = None) -> Engine:
    """Returns a warmed-up Engine for settings.model_dir; raises ArtifactError for a bad folder."""
    t0 = time.perf_counter()
    if settings.model_dir is None:
        raise ArtifactError("no model folder: set POSE_MODEL_DIR or pass --model-dir")
    config = engine_config(settings)
    opened = open_model(
        settings.model_dir, config.runtime_config(), settings.models_path, settings.cache_dir, settings.onboard_path
    )
    network = opened.network
    warm_s = network.warm_up((1, settings.max_batch))
    threads = config.session.intra_op_threads
    engine = Engine(
        network,
        opened.catalog,
        config,
        metrics,
        opened.onboarding,
        info={
            "backend": network.backend,
            "precision": network.precision,
            "threads": threads,
            "icp": settings.icp,
        },
    )
    entries = opened.catalog.entries()
    n_ok = sum(e.available for e in entries)
    cpu = cpu_summary()
    log.info(
        "loaded %s on %s/%s (%s): %d/%d objects usable, %d threads, warm-up %.0f ms, ICP %s "
        "(models building in the background), %.1f s in all",
        network.model_version,
        network.backend,
        network.precision,
        cpu,
        n_ok,
        len(entries),
        threads,
        warm_s * 1e3,
        settings.icp,
        time.perf_counter() - t0,
        extra={
            "model_version": network.model_version,
            "backend": network.backend,
            "precision": network.precision,
            "objects": n_ok,
            "threads": threads,
            "cpu": cpu,
        },
    )
    return engine
