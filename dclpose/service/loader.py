"""Builds the Engine from an artefact folder: verify, open sessions, load the caches, warm up.

Called once per process from the lifespan (after any fork). Order: manifest + graph hashes
(``verify_files``), one onnxruntime session per graph, the feature cache of every exported object
(``FeatureCache.ensure`` against its mesh when the BOP models folder is known: stale entries are
rebuilt with this encoder and logged), the onboarded objects, a warm-up run, then ready.
"""

from __future__ import annotations

import logging
import time

from dclpose.core.artifacts import ArtifactError, Manifest, check_models_info, read_manifest, verify_files
from dclpose.core.bop.models import model_path, read_models_info
from dclpose.core.feature_cache import CacheError, FeatureCache, MissingEntryError, StaleCacheError
from dclpose.service.catalog import CatalogEntry, ObjectCatalog
from dclpose.service.engine import Engine, EngineConfig
from dclpose.service.metrics import Metrics
from dclpose.service.network import OrtNetwork
from dclpose.service.onboarding import OnboardStore
from dclpose.service.pipeline import IcpConfig, WarningLimits
from dclpose.service.settings import Settings

log = logging.getLogger(__name__)


def engine_config(settings: Settings) -> EngineConfig:
    return EngineConfig(
        max_batch=settings.max_batch, max_queue_delay_ms=settings.max_queue_delay_ms,
        queue_limit=settings.queue_limit, max_image_pixels=settings.max_image_pixels,
        max_targets=settings.max_targets, max_decoded_bytes=int(settings.max_decoded_mb * 2**20),
        memory_pool_bytes=int(settings.memory_pool_mb * 2**20), memory_wait_s=settings.memory_wait_s,
        max_concurrent_onboarding=settings.max_concurrent_onboarding,
        limits=WarningLimits(settings.min_fit_score, tuple(settings.depth_range_m), settings.border_px),
        icp=IcpConfig(settings.icp))


def load_network(manifest: Manifest, variant: str, threads: int, spinning: bool = True) -> OrtNetwork:
    if variant not in manifest.pose_files:
        raise ArtifactError(f"pose variant {variant!r} is not in {manifest.root} (has {sorted(manifest.pose_files)})")
    version = manifest.model_version + ("" if variant == "fp32" else f"-{variant}")
    return OrtNetwork(manifest.path(manifest.encoder_file), manifest.path(manifest.pose_files[variant]),
                      version, manifest.n_obs, manifest.n_model, manifest.model_feature_dim, threads, spinning)


def load_export_objects(manifest: Manifest, cache: FeatureCache, models_dir, icp_models_dir=None) -> list[CatalogEntry]:
    """Returns the exported objects; unusable ones stay listed as unavailable (and are logged).

    Each entry's ``mesh_path`` (its ICP model's source) is the mesh in models_dir, or else in
    icp_models_dir (read only for the ICP, never to verify or rebuild features).
    """
    infos = {}
    if models_dir is not None:
        try:
            infos = read_models_info(models_dir / "models_info.json")
        except (OSError, ValueError) as e:
            log.error("models folder %s unusable (%s): features verified without meshes", models_dir, e)
    out = []
    for obj_id, meta in sorted(manifest.objects.items()):
        info = infos.get(obj_id)
        mesh = None if info is None else model_path(models_dir, obj_id)
        try:
            expected = meta["sha256"]  # the exported file's: a rewritten or swapped entry is not served
            if mesh is not None and mesh.is_file():
                feats, tag = cache.ensure(obj_id, mesh, info, expected)
            else:  # encoder, sampling, checksum and the manifest's sha256 verified
                feats, tag = cache.get(obj_id, expected_sha256=expected), "ok"
            if feats.features.shape != (manifest.n_model, manifest.model_feature_dim):
                raise CacheError(f"features of object {obj_id} have shape {feats.features.shape}, the graphs "
                                 f"take ({manifest.n_model}, {manifest.model_feature_dim})")
        except CacheError as e:
            status = (e.reason if isinstance(e, StaleCacheError)
                      else "missing" if isinstance(e, MissingEntryError) else "corrupt")
            log.error("object %d unavailable: feature cache %s: %s", obj_id, status, e,
                      extra={"obj_id": obj_id, "cache": status})
            out.append(CatalogEntry(obj_id, "export", status, None, float(meta["diameter_m"]), info, str(e)))
            continue
        except (OSError, ValueError) as e:  # a rebuild that could not read the mesh or write the entry
            log.error("object %d unavailable: rebuilding its features failed: %s", obj_id, e)
            out.append(CatalogEntry(obj_id, "export", "rebuild_failed", None, float(meta["diameter_m"]), info, str(e)))
            continue
        if tag != "ok":
            where = cache.rebuilt.get(obj_id)
            log.warning("object %d: feature cache %s%s", obj_id, tag, f" (written to {where})" if where else "",
                        extra={"obj_id": obj_id, "cache": tag})
        icp_mesh = mesh if mesh is not None and mesh.is_file() else None
        if icp_mesh is None and icp_models_dir is not None and model_path(icp_models_dir, obj_id).is_file():
            icp_mesh = model_path(icp_models_dir, obj_id)
        out.append(CatalogEntry(obj_id, "export", tag, feats, feats.diameter_m, info, mesh_path=icp_mesh))
    return out


def verified_models_dir(manifest: Manifest, models_dir):
    """Returns models_dir, or None where its models_info.json is the artefact's copy and does not
    match the manifest's hash (logged: the objects are then verified against the manifest only)."""
    if models_dir is None or not (models_dir / "models_info.json").is_file():
        return models_dir
    try:
        state = check_models_info(manifest, models_dir / "models_info.json")
    except ArtifactError as e:
        log.error("%s: the models folder is ignored; features are verified against the manifest only", e)
        return None
    if state == "unverified":
        log.warning("%s has no models_info hash (an export from before it was added): %s is used "
                    "unverified; re-export to cover it", manifest.root / "manifest.json",
                    models_dir / "models_info.json")
    return models_dir


def load_engine(settings: Settings, metrics: Metrics | None = None) -> Engine:
    """Returns a warmed-up Engine for settings.model_dir; raises ArtifactError for a bad folder."""
    t0 = time.perf_counter()
    if settings.model_dir is None:
        raise ArtifactError("no model folder: set POSE_MODEL_DIR or pass --model-dir")
    manifest = read_manifest(settings.model_dir)
    verify_files(manifest)
    threads = settings.intra_op_threads
    network = load_network(manifest, settings.pose_variant, threads, settings.ort_spinning)
    cache = FeatureCache(manifest.path(manifest.features_dir), manifest.encoder_sha256, network.encode,
                         manifest.n_model, manifest.sampling_seed,
                         fallback_dir=None if settings.cache_dir is None else settings.cache_dir / "features")
    entries = load_export_objects(manifest, cache, verified_models_dir(manifest, settings.models_path))
    onboarding = None
    if settings.onboard_path is not None:
        root = settings.onboard_path
        onboarding = OnboardStore(root, FeatureCache(root / "features", manifest.encoder_sha256, network.encode,
                                                     manifest.n_model, manifest.sampling_seed))
        entries += [e for e in onboarding.load() if e.obj_id not in {x.obj_id for x in entries}]
    warm_s = network.warm_up((1, settings.max_batch))
    engine = Engine(network, ObjectCatalog(entries), engine_config(settings), metrics, onboarding,
                    info={"pose_variant": settings.pose_variant, "threads": threads, "icp": settings.icp})
    n_ok = sum(e.available for e in entries)
    log.info("loaded %s: %d/%d objects usable, %d threads, warm-up %.0f ms, ICP %s (models built in %.0f ms), "
             "%.1f s in all", network.model_version, n_ok, len(entries), threads, warm_s * 1e3, settings.icp,
             engine.icp_build_s * 1e3, time.perf_counter() - t0,
             extra={"model_version": network.model_version, "objects": n_ok, "threads": threads})
    return engine
