"""Per-object model features on disk: one ``.npz`` per object, keyed by mesh and encoder hashes.

The object encoder depends on the CAD model alone, so its output is computed once per object and
kept in ``features/obj_{obj_id:06d}.npz`` (export writes them, the service reads or rebuilds them).
An entry records what it was made from: the sha256 of the source mesh (``mesh_sha256``: the PLY
and its texture, if any) and of the encoder graph (``encoder_sha256``), plus the sampling
parameters (n_points, seed). A mismatch makes the entry stale; ``get`` refuses it and ``ensure``
rebuilds it, so a stale entry is never used silently. Writes are atomic (temporary file in the
same folder, fsync, ``os.replace``) and every entry carries a checksum of its own arrays, so a
truncated or edited file reads as corrupt.

Units: ``points_m`` object frame, metres; ``points_norm`` = points_m / diameter_m is what the
graphs take. Torch-free (numpy, hashlib).
"""

from __future__ import annotations

import hashlib
import io
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from dclpose.core.artifacts import atomic_write_bytes, sha256_file
from dclpose.core.bop.models import MM_PER_M, ModelInfo
from dclpose.core.objects import sample_object_model
from dclpose.core.ply import Mesh, read_ply
from dclpose.core.preprocess import normalise_model_points

ENTRY_VERSION = 1
STATUSES = ("ok", "missing", "corrupt", "stale_mesh", "stale_encoder", "stale_params", "hash_mismatch")

Encoder = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""(points_norm (1, N, 3) float32, colors (1, N, 3) float32 in [0, 1]) -> features (1, N, C) float32."""


class CacheError(ValueError):
    """A cache entry that cannot be used: unreadable, corrupt, truncated or missing keys."""


class MissingEntryError(CacheError):
    """No cache file for the object."""


class StaleCacheError(CacheError):
    """An entry made from another mesh, encoder or sampling; ``reason`` is its status."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True, eq=False)
class ObjectFeatures:
    """One object's cached encoder output and the points it was computed from.

    Attributes:
        obj_id: BOP object id.
        points_m: (N_Y, 3) float32 sampled surface points, object frame, metres.
        colors: (N_Y, 3) float32 RGB in [0, 1].
        features: (N_Y, C) float32 encoder output for points_norm / colors.
        diameter_m: the normalisation scale (models_info diameter), metres.
        syms_R, syms_t_m: (S, 3, 3), (S, 3) float64 symmetry transformations, identity first.
        symmetric, continuous: as in ``dclpose.core.objects.ObjectModel``.
        mesh_sha256: ``mesh_sha256`` of the source mesh; encoder_sha256: sha256 of the encoder graph.
        n_points, seed: ``sample_object_model`` parameters.
    """

    obj_id: int
    points_m: np.ndarray
    colors: np.ndarray
    features: np.ndarray
    diameter_m: float
    syms_R: np.ndarray
    syms_t_m: np.ndarray
    symmetric: bool
    continuous: bool
    mesh_sha256: str
    encoder_sha256: str
    n_points: int
    seed: int

    @property
    def points_norm(self) -> np.ndarray:
        """Returns (N_Y, 3) float32 points_m / diameter_m: the graphs' points_model input."""
        return normalise_model_points(self.points_m, self.diameter_m)


_ARRAYS = ("points_m", "colors", "features", "syms_R", "syms_t_m")
_SCALARS = ("obj_id", "diameter_m", "symmetric", "continuous", "mesh_sha256", "encoder_sha256", "n_points", "seed")


def feature_path(features_dir, obj_id: int) -> Path:
    """Returns features_dir / obj_{obj_id:06d}.npz."""
    return Path(features_dir) / f"obj_{int(obj_id):06d}.npz"


def _checksum(arrays: dict, scalars: dict) -> str:
    h = hashlib.sha256()
    for k in _ARRAYS:
        a = np.ascontiguousarray(arrays[k])
        h.update(f"{k}:{a.dtype.str}:{a.shape}".encode())
        h.update(a.tobytes())
    for k in _SCALARS:
        h.update(f"{k}={scalars[k]!r};".encode())
    return h.hexdigest()


def _check_entry(e: ObjectFeatures, where: str) -> None:
    n = e.points_m.shape[0] if e.points_m.ndim == 2 else -1
    if (
        e.points_m.shape != (n, 3)
        or e.colors.shape != (n, 3)
        or e.features.ndim != 2
        or e.features.shape[0] != n
        or n != e.n_points
    ):
        raise CacheError(
            f"{where}: inconsistent shapes points_m {e.points_m.shape}, colors "
            f"{e.colors.shape}, features {e.features.shape}, n_points {e.n_points}"
        )
    if e.syms_R.ndim != 3 or e.syms_R.shape[1:] != (3, 3) or e.syms_t_m.shape != (len(e.syms_R), 3):
        raise CacheError(f"{where}: bad symmetry shapes {e.syms_R.shape}, {e.syms_t_m.shape}")
    if not (np.isfinite(e.features).all() and np.isfinite(e.points_m).all()):
        raise CacheError(f"{where}: non-finite points or features")
    if not (np.isfinite(e.diameter_m) and e.diameter_m > 0):
        raise CacheError(f"{where}: diameter_m must be > 0, got {e.diameter_m}")


def _as_entry(e: ObjectFeatures) -> ObjectFeatures:
    """A copy with the canonical dtypes (float32 points / colours / features, float64 symmetries)."""
    return replace(
        e,
        obj_id=int(e.obj_id),
        points_m=np.asarray(e.points_m, np.float32),
        colors=np.asarray(e.colors, np.float32),
        features=np.asarray(e.features, np.float32),
        diameter_m=float(e.diameter_m),
        syms_R=np.asarray(e.syms_R, np.float64),
        syms_t_m=np.asarray(e.syms_t_m, np.float64),
        symmetric=bool(e.symmetric),
        continuous=bool(e.continuous),
        mesh_sha256=str(e.mesh_sha256),
        encoder_sha256=str(e.encoder_sha256),
        n_points=int(e.n_points),
        seed=int(e.seed),
    )


def write_features(path, entry: ObjectFeatures) -> None:
    """Writes one entry atomically; a crash mid-write leaves the previous file (or none)."""
    e = _as_entry(entry)
    _check_entry(e, str(path))
    arrays = {k: getattr(e, k) for k in _ARRAYS}
    scalars = {k: getattr(e, k) for k in _SCALARS}
    buf = io.BytesIO()
    members: dict[str, Any] = {  # Any: savez's stub would match a dict of arrays against allow_pickle
        **arrays,
        **{k: np.asarray(v) for k, v in scalars.items()},
        "entry_version": np.asarray(ENTRY_VERSION),
        "checksum": np.asarray(_checksum(arrays, scalars)),
    }
    np.savez(buf, **members)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buf.getvalue())


def read_features(path) -> ObjectFeatures:
    """Returns the entry stored at path.

    Raises:
        MissingEntryError: no such file.
        CacheError: unreadable, truncated, missing keys, wrong version, bad shapes or checksum.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            raw = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise MissingEntryError(f"no feature cache entry {path}") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as err:
        raise CacheError(f"corrupt feature cache entry {path}: {err}") from None
    missing = [k for k in (*_ARRAYS, *_SCALARS, "entry_version", "checksum") if k not in raw]
    if missing:
        raise CacheError(f"corrupt feature cache entry {path}: missing keys {missing}")
    if int(raw["entry_version"]) != ENTRY_VERSION:
        raise CacheError(f"{path}: entry version {int(raw['entry_version'])} != {ENTRY_VERSION}")
    try:
        e = ObjectFeatures(**{k: raw[k] for k in _ARRAYS}, **{k: raw[k].item() for k in _SCALARS})
        e = _as_entry(e)
    except (TypeError, ValueError) as err:
        raise CacheError(f"corrupt feature cache entry {path}: {err}") from None
    _check_entry(e, str(path))
    if _checksum({k: getattr(e, k) for k in _ARRAYS}, {k: getattr(e, k) for k in _SCALARS}) != str(raw["checksum"]):
        raise CacheError(f"corrupt feature cache entry {path}: checksum mismatch (edited file?)")
    return e


def _texture_of(ply_path: Path, header: bytes) -> Path | None:
    for line in header.split(b"\n"):
        parts = line.strip().split(None, 2)
        if len(parts) == 3 and parts[0] == b"comment" and parts[1].lower() == b"texturefile":
            return ply_path.parent / parts[2].decode("utf-8", "replace").strip()
    return None


def mesh_sha256(mesh_path) -> str:
    """Returns the sha256 of a mesh's source: its PLY bytes, plus its texture image if it has one.

    Without a texture (or with a missing one) it is the PLY file's plain sha256.
    """
    mesh_path = Path(mesh_path)
    data = mesh_path.read_bytes()
    ply_hash = hashlib.sha256(data).hexdigest()
    end = data.find(b"end_header")
    tex = _texture_of(mesh_path, data[:end]) if end >= 0 else None
    if tex is None or not tex.is_file():
        return ply_hash
    tex_hash = hashlib.sha256(tex.read_bytes()).hexdigest()
    return hashlib.sha256(f"ply:{ply_hash};texture:{tex_hash}".encode()).hexdigest()


def load_mesh_m(mesh_path) -> Mesh:
    """Returns a BOP mesh (millimetres on disk) with vertices in metres, like ``load_model``."""
    mesh = read_ply(mesh_path)
    return replace(mesh, vertices=mesh.vertices / MM_PER_M)


class FeatureCache:
    """The feature folder of one encoder: verified reads, stale detection and rebuilds.

    Args:
        features_dir: folder of ``obj_XXXXXX.npz`` entries (created on the first build).
        encoder_sha256: sha256 of the encoder graph; entries from another encoder are stale.
        encode: the encoder (``Encoder``), used only to (re)build entries; None for a read-only cache.
        n_points, seed: ``sample_object_model`` parameters (manifest n_model / sampling_seed).
        fallback_dir: a writable folder for rebuilt entries where ``features_dir`` cannot be written
            (a read-only model folder: the image's ``/models/demo``, a read-only volume). Entries
            written there are never read back: they are what this process built from the mesh it
            verified and the encoder it loaded, served from memory; the next start checks the
            export's own entry again (and rebuilds again if it is still stale).
    """

    def __init__(
        self, features_dir, encoder_sha256: str, encode: Encoder | None, n_points: int, seed: int, fallback_dir=None
    ):
        self.features_dir = Path(features_dir)
        self.fallback_dir = None if fallback_dir is None else Path(fallback_dir)
        self.rebuilt: dict[int, Path] = {}  # obj_id -> where this process wrote its rebuilt entry
        self.encoder_sha256 = encoder_sha256
        self.encode = encode
        self.n_points = int(n_points)
        self.seed = int(seed)

    def path(self, obj_id: int) -> Path:
        return feature_path(self.features_dir, obj_id)

    def _check(
        self, obj_id: int, mesh_path, expected_sha256: str | None = None
    ) -> tuple[str, ObjectFeatures | None, str]:
        """Returns (status, entry or None, a human-readable reason).

        ``expected_sha256`` (the manifest's hash of the exported file) is checked last: an entry that
        is otherwise fine but is not the file the export wrote (rewritten for another object, a
        rebuild, a zeroed hash in the manifest) is ``hash_mismatch``: rebuilt by ``ensure``, refused
        by ``get``. Its internal checksum cannot tell: anyone can recompute it."""
        path = self.path(obj_id)
        try:
            e = read_features(path)
        except MissingEntryError as err:
            return "missing", None, str(err)
        except CacheError as err:
            return "corrupt", None, str(err)
        if e.obj_id != int(obj_id):
            return "corrupt", None, f"{path} holds object {e.obj_id}, not {obj_id}"
        if e.encoder_sha256 != self.encoder_sha256:
            return (
                "stale_encoder",
                e,
                (f"{path} was encoded by {e.encoder_sha256[:12]}..., the encoder is {self.encoder_sha256[:12]}..."),
            )
        if (e.n_points, e.seed) != (self.n_points, self.seed):
            return (
                "stale_params",
                e,
                (f"{path} has n_points={e.n_points}, seed={e.seed}; expected {self.n_points}, {self.seed}"),
            )
        if mesh_path is not None:
            got = mesh_sha256(mesh_path)
            if got != e.mesh_sha256:
                return (
                    "stale_mesh",
                    e,
                    (f"{path} was built from mesh {e.mesh_sha256[:12]}..., {mesh_path} is now {got[:12]}..."),
                )
        if expected_sha256 is not None:
            got = sha256_file(path)
            if got != expected_sha256:
                return (
                    "hash_mismatch",
                    e,
                    (
                        f"{path} has sha256 {got[:12]}..., the manifest says "
                        f"{str(expected_sha256)[:12]}... (not the exported file)"
                    ),
                )
        return "ok", e, ""

    def status(self, obj_id: int, mesh_path=None, expected_sha256: str | None = None) -> str:
        """Returns one of STATUSES; the mesh hash is checked only when mesh_path is given, the
        file's own sha256 only when expected_sha256 is."""
        return self._check(obj_id, mesh_path, expected_sha256)[0]

    def get(self, obj_id: int, mesh_path=None, expected_sha256: str | None = None) -> ObjectFeatures:
        """Returns the verified entry.

        Raises:
            MissingEntryError / CacheError: no entry, or a corrupt one.
            StaleCacheError: made from another encoder, sampling or (if mesh_path given) mesh, or
                (if expected_sha256 given) not the file with that sha256.
        """
        status, entry, why = self._check(obj_id, mesh_path, expected_sha256)
        if status == "ok":
            assert entry is not None  # _check returns the entry with "ok"
            return entry
        if status == "missing":
            raise MissingEntryError(why)
        if status == "corrupt":
            raise CacheError(why)
        raise StaleCacheError(status, why)

    def build(self, obj_id: int, mesh_m: Mesh, info: ModelInfo, mesh_sha256: str) -> ObjectFeatures:
        """Samples the mesh (metres), encodes it, writes the entry atomically and returns it."""
        if int(info.obj_id) != int(obj_id):
            raise ValueError(f"info is for object {info.obj_id}, not {obj_id}")
        if self.encode is None:
            raise RuntimeError("this feature cache is read-only (no encoder): it cannot rebuild entries")
        obj = sample_object_model(mesh_m, info, self.n_points, self.seed)
        entry = ObjectFeatures(
            obj_id=int(obj_id),
            points_m=obj.points_m.astype(np.float32),
            colors=obj.colors,
            features=np.zeros((self.n_points, 0), np.float32),
            diameter_m=obj.diameter_m,
            syms_R=obj.syms_R,
            syms_t_m=obj.syms_t_m,
            symmetric=obj.symmetric,
            continuous=obj.continuous,
            mesh_sha256=mesh_sha256,
            encoder_sha256=self.encoder_sha256,
            n_points=self.n_points,
            seed=self.seed,
        )
        pts = entry.points_norm[None]  # (1, N_Y, 3), exactly what the pose graph gets later
        feats = np.asarray(self.encode(pts, entry.colors[None].astype(np.float32)))
        if feats.ndim != 3 or feats.shape[:2] != (1, self.n_points):
            raise ValueError(f"the encoder returned shape {feats.shape}, expected (1, {self.n_points}, C)")
        entry = replace(entry, features=feats[0].astype(np.float32))
        path = self.path(obj_id)
        try:
            write_features(path, entry)
        except OSError:
            if self.fallback_dir is None:
                raise
            path = feature_path(self.fallback_dir, obj_id)  # read-only features_dir
            write_features(path, entry)
        self.rebuilt[int(obj_id)] = path
        return entry

    def ensure(
        self, obj_id: int, mesh_path, info: ModelInfo, expected_sha256: str | None = None
    ) -> tuple[ObjectFeatures, str]:
        """Returns (entry, "ok") if the cached entry is valid, else rebuilds it from the mesh file.

        mesh_path is a BOP PLY in millimetres. The returned tag is "ok" or "rebuilt:<reason>",
        reason one of STATUSES or "stale_info" (models_info diameter or symmetry type changed).
        With expected_sha256 (the manifest's hash of the exported file) an entry that is not that
        file is rebuilt ("rebuilt:hash_mismatch"), on every start while the manifest says otherwise.
        """
        status, entry, _ = self._check(obj_id, mesh_path, expected_sha256)
        if status == "ok":
            assert entry is not None  # _check returns the entry with "ok"
            if (
                not np.isclose(entry.diameter_m, info.diameter_m, rtol=0, atol=1e-9)
                or entry.symmetric != bool(info.is_symmetric)
                or entry.continuous != (len(info.symmetries_continuous) > 0)
            ):
                status = "stale_info"
            else:
                return entry, "ok"
        mesh_hash = mesh_sha256(mesh_path)
        return self.build(obj_id, load_mesh_m(mesh_path), info, mesh_hash), f"rebuilt:{status}"
