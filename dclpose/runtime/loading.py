"""Opens an artefact folder for inference: verify, open sessions, load and verify the feature caches.

Order: manifest + graph hashes (``verify_files``), one onnxruntime session per graph, the feature
cache of every exported object (``FeatureCache.ensure`` against its mesh when the BOP models folder
is known: stale entries are rebuilt with this encoder and logged), the onboarded objects. Every
driver opens a model folder here (``open_model``); the service then warms up and serves.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

from dclpose.core.artifacts import ArtifactError, Manifest, check_models_info, read_manifest, verify_files
from dclpose.core.bop.models import model_path, read_models_info
from dclpose.core.feature_cache import CacheError, FeatureCache, MissingEntryError, StaleCacheError
from dclpose.runtime.catalog import CatalogEntry, ObjectCatalog
from dclpose.runtime.config import RuntimeConfig
from dclpose.runtime.network import OnnxNetwork
from dclpose.runtime.onboarding import OnboardStore
from dclpose.runtime.sessions import SessionConfig, limit_blas_threads

log = logging.getLogger(__name__)


def pose_file_key(precision: str) -> str:
    """The manifest's pose graph a (resolved) precision runs: ``int8`` its own, fp32 and bf16 the
    fp32 graph (bf16 is how openvino computes it)."""
    return "int8" if precision == "int8" else "fp32"


def model_version_of(manifest: Manifest, precision: str) -> str:
    """The manifest's model_version, suffixed with the precision where it is not fp32: answers of
    different precisions differ, so they carry different versions."""
    return manifest.model_version + ("" if precision == "fp32" else f"-{precision}")


def load_network(manifest: Manifest, session: SessionConfig = SessionConfig()) -> OnnxNetwork:
    """Returns the folder's encoder and pose graph on `session`'s backend and precision (``int8``
    needs the folder's int8 graph)."""
    session = session.resolved()
    key = pose_file_key(session.precision)
    if key not in manifest.pose_files:
        raise ArtifactError(
            f"precision {session.precision!r} needs the {key} pose graph, which {manifest.root} does not "
            f"have (has {sorted(manifest.pose_files)})"
        )
    return OnnxNetwork(
        manifest.path(manifest.encoder_file),
        manifest.path(manifest.pose_files[key]),
        model_version_of(manifest, session.precision),
        manifest.n_obs,
        manifest.n_model,
        manifest.model_feature_dim,
        session,
    )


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
            if info is not None and mesh is not None and mesh.is_file():
                feats, tag = cache.ensure(obj_id, mesh, info, expected)
            else:  # encoder, sampling, checksum and the manifest's sha256 verified
                feats, tag = cache.get(obj_id, expected_sha256=expected), "ok"
            if feats.features.shape != (manifest.n_model, manifest.model_feature_dim):
                raise CacheError(
                    f"features of object {obj_id} have shape {feats.features.shape}, the graphs "
                    f"take ({manifest.n_model}, {manifest.model_feature_dim})"
                )
        except CacheError as e:
            status = (
                e.reason
                if isinstance(e, StaleCacheError)
                else "missing"
                if isinstance(e, MissingEntryError)
                else "corrupt"
            )
            log.error(
                "object %d unavailable: feature cache %s: %s",
                obj_id,
                status,
                e,
                extra={"obj_id": obj_id, "cache": status},
            )
            out.append(CatalogEntry(obj_id, "export", status, None, float(meta["diameter_m"]), info, str(e)))
            continue
        except (OSError, ValueError) as e:  # a rebuild that could not read the mesh or write the entry
            log.error("object %d unavailable: rebuilding its features failed: %s", obj_id, e)
            out.append(CatalogEntry(obj_id, "export", "rebuild_failed", None, float(meta["diameter_m"]), info, str(e)))
            continue
        if tag != "ok":
            where = cache.rebuilt.get(obj_id)
            log.warning(
                "object %d: feature cache %s%s",
                obj_id,
                tag,
                f" (written to {where})" if where else "",
                extra={"obj_id": obj_id, "cache": tag},
            )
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
        log.warning(
            "%s has no models_info hash (an export from before it was added): %s is used "
            "unverified; re-export to cover it",
            manifest.root / "manifest.json",
            models_dir / "models_info.json",
        )
    return models_dir


@dataclass
class OpenedModel:
    """An artefact folder opened for inference."""

    manifest: Manifest
    network: OnnxNetwork
    catalog: ObjectCatalog
    onboarding: OnboardStore | None


def open_model(
    model_dir: Path,
    config: RuntimeConfig = RuntimeConfig(),
    models_dir: Path | None = None,
    cache_dir: Path | None = None,
    onboard_dir: Path | None = None,
    icp_models_dir: Path | None = None,
) -> OpenedModel:
    """Opens `model_dir`: verifies its files, opens the sessions, loads every exported object's
    features (verified against `models_dir`'s meshes where given, rebuilt into `cache_dir` when
    stale and the folder is read-only) and the onboarded objects of `onboard_dir` (None: no
    onboarding). Unusable objects stay in the catalogue as unavailable. ArtifactError for a bad folder.

    `icp_models_dir`: meshes read only for the ICP models, never to verify or rebuild features (the
    Ray engine passes the folder's own copy, <model_dir>/models, when it verifies read-only)."""
    manifest = read_manifest(model_dir)
    verify_files(manifest)
    limit_blas_threads(config.blas_threads)
    network = load_network(manifest, config.session)
    cache = FeatureCache(
        manifest.path(manifest.features_dir),
        manifest.encoder_sha256,
        network.encode,
        manifest.n_model,
        manifest.sampling_seed,
        fallback_dir=None if cache_dir is None else Path(cache_dir) / "features",
    )
    entries = load_export_objects(manifest, cache, verified_models_dir(manifest, models_dir), icp_models_dir)
    onboarding = None
    if onboard_dir is not None:
        root = Path(onboard_dir)
        onboarding = OnboardStore(
            root,
            FeatureCache(
                root / "features", manifest.encoder_sha256, network.encode, manifest.n_model, manifest.sampling_seed
            ),
        )
        entries += [e for e in onboarding.load() if e.obj_id not in {x.obj_id for x in entries}]
    catalog = ObjectCatalog(entries)
    if onboarding is not None:
        onboarding.attach(catalog)  # objects other processes onboard into the folder
    return OpenedModel(manifest, network, catalog, onboarding)
