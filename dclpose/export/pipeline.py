"""``export_artifacts``: a checkpoint and a BOP models folder -> a verified artefact folder.

Steps (each logged at INFO): load the checkpoint; export object_encoder.onnx and pose.onnx
(``dclpose.export.graphs``) and run the full ONNX checker on both; build the feature cache for every
object with the *exported* encoder through onnxruntime (export and serving share the encoder);
check onnxruntime against torch (``dclpose.export.parity``); optionally quantise the pose graph to int8;
write manifest.json last. Everything is written into a staging folder next to ``out_dir`` and
renamed into place at the end, so a failed export leaves no half folder behind.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import importlib.metadata
import logging
import os
import platform
import shutil
import subprocess
from collections.abc import Sequence
from pathlib import Path

from dclpose.core.artifacts import FORMAT_VERSION, Manifest, read_manifest, sha256_file, verify_files, write_manifest
from dclpose.core.bop.models import load_model, model_path, read_models_info, write_models_info
from dclpose.core.feature_cache import FeatureCache, feature_path, mesh_sha256
from dclpose.export.graphs import DEFAULT_OPSET, check_exportable, check_onnx, export_encoder, export_pose
from dclpose.export.parity import ParityError, ParityReport, Tolerances, check_parity
from dclpose.export.runtime import export_network
from dclpose.model.checkpoint import load_model_checkpoint
from dclpose.model.config import DCLConfig

log = logging.getLogger(__name__)

ENCODER_FILE = "object_encoder.onnx"
POSE_FILE = "pose.onnx"
POSE_INT8_FILE = "pose_int8.onnx"
FEATURES_DIR = "features"
MODELS_DIR = "models"  # a copy of the exported objects' BOP models (the service reads it)
_PACKAGES = ("torch", "onnx", "onnxruntime", "onnxscript", "numpy")


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def git_commit(repo=Path(__file__).resolve().parents[2]) -> str | None:
    """Returns ``git rev-parse HEAD`` of the project, or None outside a git checkout."""
    try:
        r = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return (r.stdout.strip() or None) if r.returncode == 0 else None


def preset_name(cfg: DCLConfig, ckpt: dict) -> str:
    """Returns the preset whose config equals cfg ('tiny', 'demo', 'paper'), else '<preset>-custom'."""
    for name in ("tiny", "demo", "paper"):
        if cfg == getattr(DCLConfig, name)():
            return name
    preset = (ckpt.get("train") or {}).get("preset")
    return f"{preset}-custom" if preset else "custom"


def _publish(staging: Path, out_dir: Path, overwrite: bool) -> None:
    if out_dir.exists():
        if not overwrite:
            raise FileExistsError(f"{out_dir} exists (pass overwrite=True / --overwrite to replace it)")
        old = out_dir.with_name(f".{out_dir.name}.old-{os.getpid()}")
        os.replace(out_dir, old)
        os.replace(staging, out_dir)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(staging, out_dir)


def export_artifacts(
    checkpoint,
    models_dir,
    out_dir,
    opset: int = DEFAULT_OPSET,
    pose_batch_dynamic: bool = True,
    sampling_seed: int = 0,
    obj_ids: Sequence[int] | None = None,
    name: str | None = None,
    threads: int = 1,
    parity_batches: Sequence[int] = (1, 8),
    tolerances: Tolerances = Tolerances(),
    strict_parity: bool = True,
    int8: str | None = None,
    int8_coverage: float = 0.8,
    calibration_data: tuple[Path, str] | None = None,
    calibration_samples: int = 64,
    overwrite: bool = False,
    refine_iters: int | None = None,
) -> Manifest:
    """Exports a DCLNet checkpoint to an artefact folder and returns its (verified) Manifest.

    Args:
        checkpoint: a ``dclpose.model.checkpoint`` file (holds its DCLConfig).
        models_dir: BOP models folder (models_info.json, obj_XXXXXX.ply in mm).
        out_dir: the artefact folder to create (FileExistsError if it exists, unless overwrite).
        opset: ONNX opset (18: see ``dclpose.export.graphs``).
        pose_batch_dynamic: dynamic batch axis on pose.onnx (else batch 1).
        sampling_seed: ``sample_object_model`` seed; 0 is what ``dclpose.model.train`` uses.
        obj_ids: objects to cache (default: every object of models_info.json).
        name: model name in ``model_version`` (default: the checkpoint's preset or 'custom').
        threads: onnxruntime intra-op threads for the encoder, parity and calibration.
        parity_batches / tolerances / strict_parity: parity runs (batch sizes; pose_batch_dynamic
            False checks batch 1 only); with strict_parity a failure raises ParityError and nothing
            is written, else it is recorded in ``extra["parity"]``.
        int8: None, "full" or "largest": also write pose_int8.onnx (``dclpose.export.quantize``); its
            parity is recorded, never enforced.
        calibration_data: (BOP root, split) for int8 calibration; synthetic views if None.
        refine_iters: DCL-Net refinement iterations unrolled in pose.onnx, 0 up to the trained
            number (None: the trained number). Each one is ~11 % of the demo graph's FLOPs; fewer
            is an inference-time choice (the weights are the same), recorded in ``extra``.
    """
    checkpoint, models_dir, out_dir = Path(checkpoint), Path(models_dir), Path(out_dir)
    if out_dir.exists() and not overwrite:
        raise FileExistsError(f"{out_dir} exists (pass overwrite=True / --overwrite to replace it)")
    infos = read_models_info(models_dir / "models_info.json")
    ids = sorted(infos) if obj_ids is None else sorted(int(i) for i in obj_ids)
    unknown = [i for i in ids if i not in infos]
    if unknown or not ids:
        raise ValueError(f"objects {unknown or '(none)'} are not in {models_dir / 'models_info.json'}")

    net, cfg, ckpt = load_model_checkpoint(checkpoint)
    check_exportable(net)
    if refine_iters is not None:
        if not 0 <= int(refine_iters) <= cfg.refine_iters:
            raise ValueError(
                f"refine_iters must be 0..{cfg.refine_iters} (the checkpoint's trained number), got {refine_iters}"
            )
        net.refine_iters = int(refine_iters)
    name = name or preset_name(cfg, ckpt)
    log.info(
        "checkpoint %s: %s config, N_X=%d, N_Y=%d, grid %d^3, %d refinement steps",
        checkpoint,
        name,
        cfg.n_obs,
        cfg.n_model,
        cfg.grid,
        net.refine_iters,
    )

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    staging = out_dir.with_name(f".{out_dir.name}.staging-{os.getpid()}")
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    try:
        log.info("exporting %s (opset %d, dynamo)", ENCODER_FILE, opset)
        export_encoder(net, staging / ENCODER_FILE, opset)
        log.info(
            "exporting %s (opset %d, dynamo, %s batch)",
            POSE_FILE,
            opset,
            "dynamic" if pose_batch_dynamic else "fixed 1",
        )
        export_pose(net, staging / POSE_FILE, opset, dynamic_batch=pose_batch_dynamic)
        graphs = {}
        for rel in (ENCODER_FILE, POSE_FILE):
            graphs[rel] = check_onnx(staging / rel)
            log.info("onnx full check passed: %s (%d nodes)", rel, graphs[rel]["nodes"])

        encoder_sha = sha256_file(staging / ENCODER_FILE)
        network = export_network(
            staging / ENCODER_FILE, staging / POSE_FILE, cfg.n_obs, cfg.n_model, net.model_feature_dim, threads
        )  # the features: what the service would build
        cache = FeatureCache(staging / FEATURES_DIR, encoder_sha, network.encode, cfg.n_model, sampling_seed)
        objects, entries = {}, []
        for k, oid in enumerate(ids):
            mesh_file = model_path(models_dir, oid)
            entry = cache.build(oid, load_model(models_dir, oid), infos[oid], mesh_sha256(mesh_file))
            rel = f"{FEATURES_DIR}/{feature_path('', oid).name}"
            objects[oid] = {
                "file": rel,
                "sha256": sha256_file(staging / rel),
                "mesh_sha256": entry.mesh_sha256,
                "diameter_m": entry.diameter_m,
            }
            entries.append(entry)
            log.info("features %d/%d: object %d (%.0f mm) -> %s", k + 1, len(ids), oid, entry.diameter_m * 1000, rel)

        _copy_models(models_dir, staging / MODELS_DIR, ids)
        models_info = {
            "file": f"{MODELS_DIR}/models_info.json",
            "sha256": sha256_file(staging / MODELS_DIR / "models_info.json"),
        }
        batches = tuple(parity_batches) if pose_batch_dynamic else (1,)
        clouds = [(e.points_norm, e.colors) for e in entries[:8]]
        diameter = max(e.diameter_m for e in entries)

        def parity(pose_file: str) -> ParityReport:
            """The parity report of the staged encoder and ``pose_file`` against the torch network (logged)."""
            report = check_parity(
                net,
                staging / ENCODER_FILE,
                staging / pose_file,
                diameter_m=diameter,
                batches=batches,
                model_clouds=clouds,
                tolerances=tolerances,
                threads=threads,
            )
            log.info("%s", report.format_table())
            return report

        report = parity(POSE_FILE)
        if strict_parity:
            report.raise_if_failed()
        extra_parity = {"fp32": report.to_dict()}

        pose_files = {"fp32": POSE_FILE}
        quant = None
        if int8:
            from dclpose.export.quantize import bop_calibration, quantize_pose, synthetic_calibration

            if calibration_data is not None:
                calib = bop_calibration(
                    calibration_data[0], calibration_data[1], entries, cfg.n_obs, calibration_samples
                )
            else:
                calib = synthetic_calibration(entries, cfg.n_obs, calibration_samples)
            log.info("int8 (%s): calibrating on %d samples", int8, len(calib))
            info = quantize_pose(
                staging / POSE_FILE, staging / POSE_INT8_FILE, calib, mode=int8, coverage=int8_coverage
            )
            graphs[POSE_INT8_FILE] = check_onnx(staging / POSE_INT8_FILE)
            extra_parity["int8"] = parity(POSE_INT8_FILE).to_dict()
            pose_files["int8"] = POSE_INT8_FILE
            quant = dataclasses.asdict(info)

        files = {rel: sha256_file(staging / rel) for rel in [ENCODER_FILE, *pose_files.values()]}
        manifest = Manifest(
            root=staging,
            format_version=FORMAT_VERSION,
            model_version=f"dclnet-{name}-{files[POSE_FILE][:12]}",
            config=cfg.to_dict(),
            n_obs=cfg.n_obs,
            n_model=cfg.n_model,
            model_feature_dim=net.model_feature_dim,
            grid=cfg.grid,
            opset=opset,
            color_mean=tuple(cfg.color_mean),
            color_std=tuple(cfg.color_std),
            encoder_file=ENCODER_FILE,
            pose_files=pose_files,
            features_dir=FEATURES_DIR,
            sampling_seed=int(sampling_seed),
            files=files,
            objects=objects,
            models_info=models_info,
            extra={
                "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                "git_commit": git_commit(),
                "versions": package_versions(),
                "exporter": {
                    "torch.onnx.export": "dynamo",
                    "opset": opset,
                    "batchnorm_folded": True,
                    "pose_batch_dynamic": bool(pose_batch_dynamic),
                },
                "checkpoint": {
                    "path": str(checkpoint),
                    "sha256": sha256_file(checkpoint),
                    "step": (ckpt.get("schedule") or {}).get("step"),
                },
                "refine_iters": int(net.refine_iters),
                "graphs": graphs,
                "parity": extra_parity,
                "int8": quant,
                "units": {
                    "points": "metres / diameter_m (observed: minus their centroid)",
                    "t": "t_m = centre_m + diameter_m * t_norm",
                    "colors": "RGB in [0, 1]",
                },
            },
        )
        write_manifest(staging, manifest)
        verify_files(read_manifest(staging), include_features=True)
        _publish(staging, out_dir, overwrite)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    log.info("wrote %s (%s)", out_dir, manifest.model_version)
    return read_manifest(out_dir)


def _copy_models(models_dir: Path, dest: Path, ids: Sequence[int]) -> None:
    """Copies the exported objects' BOP models (PLY in mm, textures, models_info.json) into the
    artefact folder, so the service can check meshes and rebuild stale cache entries on its own."""
    dest.mkdir(parents=True, exist_ok=True)
    infos = read_models_info(models_dir / "models_info.json")
    write_models_info(dest / "models_info.json", {i: infos[i] for i in ids})
    for oid in ids:
        ply = model_path(models_dir, oid)
        shutil.copy2(ply, dest / ply.name)
        texture = load_model(models_dir, oid).texture_file
        if texture is not None and Path(texture).is_file():
            shutil.copy2(texture, dest / Path(texture).name)


__all__ = ["export_artifacts", "ParityError", "ENCODER_FILE", "POSE_FILE", "POSE_INT8_FILE", "FEATURES_DIR"]
