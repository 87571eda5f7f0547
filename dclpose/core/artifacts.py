"""The exported artefact folder and its ``manifest.json`` (torch-free: numpy / json / hashlib only).

Layout written by ``dclpose.export.export_artifacts`` and read by the service::

    <root>/manifest.json          this module's Manifest, written last (a folder without it is unusable)
    <root>/object_encoder.onnx    CAD points + colours -> per-point model features
    <root>/pose.onnx              observation + one object's cached features -> R, t_norm, confidences
    <root>/pose_int8.onnx         only if shipped (``pose_files["int8"]``)
    <root>/features/obj_XXXXXX.npz  one feature-cache entry per object (``dclpose.core.feature_cache``)
    <root>/models/                a copy of the objects' BOP models; its models_info.json is hashed
                                  in ``models_info`` (manifests written before that lack the key)

Graph contract (names are the ONNX input / output names; all float32; B is dynamic; N_X = n_obs,
N_Y = n_model and C = model_feature_dim are fixed):

    object_encoder.onnx  points_model (B, N_Y, 3) object frame / diameter, colors_model (B, N_Y, 3)
                         RGB in [0, 1]  ->  model_features (B, N_Y, C)
    pose.onnx            points_obs (B, N_X, 3) (camera m - centroid m) / diameter, colors_obs
                         (B, N_X, 3) RGB in [0, 1], model_features (B, N_Y, C), points_model (B, N_Y, 3)
                         ->  R (B, 3, 3) object -> camera, t_norm (B, 3), conf_obs (B, N_X) in (0, 1),
                         pose_confidence (B,)

Colours are normalised inside the graphs (``color_mean`` / ``color_std`` are informational).
t_m = centre_m + diameter_m * t_norm (``dclpose.core.preprocess.denormalise_translation``).
Feed a graph only the inputs it declares (read them by name from the session).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from dclpose.core.fileio import atomic_write_bytes  # noqa: F401  (re-exported)

FORMAT_VERSION = 1
MANIFEST_NAME = "manifest.json"
_CHUNK = 1 << 20


class ArtifactError(ValueError):
    """An artefact folder that cannot be used: missing or tampered file, bad manifest."""


def sha256_file(path) -> str:
    """Returns the hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(_CHUNK), b""):
            h.update(chunk)
    return h.hexdigest()


@dataclass(frozen=True)
class Manifest:
    """What an artefact folder holds; see the module docstring for the graph contract.

    Attributes:
        root: the artefact folder (not stored in the JSON).
        format_version: layout version, ``FORMAT_VERSION``.
        model_version: ``dclnet-<name>-<first 12 hex of pose.onnx's sha256>``.
        config: ``DCLConfig.to_dict()`` of the exported network.
        n_obs, n_model: N_X, N_Y points the graphs take; model_feature_dim: C; grid: G; opset.
        color_mean, color_std: the colour normalisation applied inside the graphs (informational).
        encoder_file: the object encoder graph, relative to root.
        pose_files: precision -> pose graph, e.g. {"fp32": "pose.onnx"}.
        features_dir: the feature-cache folder, relative to root.
        sampling_seed: seed of ``dclpose.core.objects.sample_object_model`` for the cached points.
        files: relative path -> sha256 of every graph file.
        objects: obj_id -> {"file", "sha256", "mesh_sha256", "diameter_m"} of the cached features.
        extra: provenance and checks (package versions, git commit, created_utc, parity, ...).
        models_info: {"file": "models/models_info.json", "sha256": ...} of the models copy, or None
            (manifests written before it was added; such folders load, unverified, with a warning).
    """

    root: Path
    format_version: int
    model_version: str
    config: dict
    n_obs: int
    n_model: int
    model_feature_dim: int
    grid: int
    opset: int
    color_mean: tuple
    color_std: tuple
    encoder_file: str
    pose_files: dict
    features_dir: str
    sampling_seed: int
    files: dict
    objects: dict
    extra: dict = field(default_factory=dict)
    models_info: dict | None = None

    def path(self, rel: str) -> Path:
        """Returns root / rel; ArtifactError if rel leaves the folder."""
        p = (Path(self.root) / rel).resolve()
        root = Path(self.root).resolve()
        if p != root and root not in p.parents:
            raise ArtifactError(f"manifest path {rel!r} points outside the artefact folder {root}")
        return p

    @property
    def encoder_sha256(self) -> str:
        """The sha256 of the encoder graph (the feature cache's encoder key)."""
        return self.files[self.encoder_file]

    def to_json_dict(self) -> dict:
        d = asdict(self)
        d.pop("root")
        d["color_mean"], d["color_std"] = list(self.color_mean), list(self.color_std)
        d["objects"] = {str(k): v for k, v in sorted(self.objects.items())}
        if d["models_info"] is None:  # the layout of manifests written before the key existed
            d.pop("models_info")
        return d


_REQUIRED = {
    "format_version": int,
    "model_version": str,
    "config": dict,
    "n_obs": int,
    "n_model": int,
    "model_feature_dim": int,
    "grid": int,
    "opset": int,
    "color_mean": list,
    "color_std": list,
    "encoder_file": str,
    "pose_files": dict,
    "features_dir": str,
    "sampling_seed": int,
    "files": dict,
    "objects": dict,
}


def read_manifest(root) -> Manifest:
    """Returns the Manifest of an artefact folder.

    Raises:
        ArtifactError: no folder / no manifest.json, invalid JSON, wrong format_version, missing or
            mistyped keys, or graph files not listed in ``files``.
    """
    root = Path(root)
    path = root / MANIFEST_NAME
    if not root.is_dir():
        raise ArtifactError(f"artefact folder not found: {root}")
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ArtifactError(f"no {MANIFEST_NAME} in {root} (an unfinished or foreign export?)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ArtifactError(f"invalid JSON in {path}: {e}") from None
    if not isinstance(raw, dict):
        raise ArtifactError(f"{path}: expected a JSON object")
    if raw.get("format_version") != FORMAT_VERSION:
        raise ArtifactError(
            f"{path}: format_version {raw.get('format_version')!r} is not supported (this code reads {FORMAT_VERSION})"
        )
    for key, typ in _REQUIRED.items():
        if key not in raw:
            raise ArtifactError(f"{path}: missing key {key!r}")
        if not isinstance(raw[key], typ) or (typ is int and isinstance(raw[key], bool)):
            raise ArtifactError(f"{path}: {key!r} must be {typ.__name__}, got {type(raw[key]).__name__}")
    if "fp32" not in raw["pose_files"]:
        raise ArtifactError(f"{path}: pose_files has no 'fp32' graph")
    for rel in [raw["encoder_file"], *raw["pose_files"].values()]:
        if rel not in raw["files"]:
            raise ArtifactError(f"{path}: graph {rel!r} has no sha256 in 'files'")
    try:
        objects = {int(k): dict(v) for k, v in raw["objects"].items()}
    except (TypeError, ValueError):
        raise ArtifactError(f"{path}: 'objects' must map integer object ids to entries") from None
    for oid, entry in objects.items():
        missing = {"file", "sha256", "mesh_sha256", "diameter_m"} - set(entry)
        if missing:
            raise ArtifactError(f"{path}: object {oid} lacks {sorted(missing)}")
    models_info = raw.get("models_info")
    if models_info is not None and not (
        isinstance(models_info, dict)
        and isinstance(models_info.get("file"), str)
        and isinstance(models_info.get("sha256"), str)
    ):
        raise ArtifactError(f"{path}: 'models_info' must be {{'file': str, 'sha256': str}}")
    return Manifest(
        root=root,
        format_version=raw["format_version"],
        model_version=raw["model_version"],
        config=raw["config"],
        n_obs=raw["n_obs"],
        n_model=raw["n_model"],
        model_feature_dim=raw["model_feature_dim"],
        grid=raw["grid"],
        opset=raw["opset"],
        color_mean=tuple(raw["color_mean"]),
        color_std=tuple(raw["color_std"]),
        encoder_file=raw["encoder_file"],
        pose_files=dict(raw["pose_files"]),
        features_dir=raw["features_dir"],
        sampling_seed=raw["sampling_seed"],
        files=dict(raw["files"]),
        objects=objects,
        extra=dict(raw.get("extra", {})),
        models_info=None if models_info is None else dict(models_info),
    )


def write_manifest(root, manifest: Manifest) -> None:
    """Writes ``root/manifest.json`` atomically (``root`` wins over ``manifest.root``)."""
    text = json.dumps(manifest.to_json_dict(), indent=2, sort_keys=False, allow_nan=False) + "\n"
    atomic_write_bytes(Path(root) / MANIFEST_NAME, text.encode("utf-8"))


def verify_files(manifest: Manifest, include_features: bool = False) -> None:
    """Checks the sha256 of every file in ``manifest.files`` (and of the feature files if asked).

    Raises:
        ArtifactError: naming the first missing or mismatching file.
    """
    items = list(manifest.files.items())
    if include_features:
        items += [(e["file"], e["sha256"]) for _, e in sorted(manifest.objects.items())]
    for rel, expected in items:
        p = manifest.path(rel)
        if not p.is_file():
            raise ArtifactError(f"artefact file missing: {rel} (expected in {manifest.root})")
        got = sha256_file(p)
        if got != expected:
            raise ArtifactError(
                f"artefact file {rel} has sha256 {got[:12]}..., the manifest says "
                f"{expected[:12]}... (modified or truncated)"
            )
    # model_version names the fp32 pose graph (dclnet-<name>-<first 12 hex of its sha256>): a manifest
    # edited to claim another version, or a graph swapped with its hash, is refused
    pose_rel = manifest.pose_files.get("fp32")
    if pose_rel in manifest.files:
        suffix = manifest.files[pose_rel][:12]
        if not manifest.model_version.endswith("-" + suffix):
            raise ArtifactError(
                f"model_version {manifest.model_version!r} does not name {pose_rel} (sha256 {suffix}...): "
                f"it must end with '-{suffix}' (was the manifest edited?)"
            )


def check_models_info(manifest: Manifest, models_info_path) -> str:
    """Checks a models_info.json against the manifest's ``models_info`` hash.

    Returns "ok" (it is the manifest's file and its sha256 matches), "unverified" (it is the
    manifest's file, but the manifest predates the hash) or "external" (another folder's file, e.g.
    POSE_MODELS_DIR: the manifest says nothing about it).

    Raises:
        ArtifactError: the manifest's file with another sha256 (edited or replaced).
    """
    rel = (manifest.models_info or {}).get("file", "models/models_info.json")
    path = Path(models_info_path).resolve()
    if path != manifest.path(rel):
        return "external"
    if manifest.models_info is None:
        return "unverified"
    got = sha256_file(path)
    if got != manifest.models_info["sha256"]:
        raise ArtifactError(
            f"artefact file {rel} has sha256 {got[:12]}..., the manifest says "
            f"{manifest.models_info['sha256'][:12]}... (modified or replaced)"
        )
    return "ok"
