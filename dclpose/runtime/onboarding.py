"""Onboarding a CAD model at run time: parse, check units and size, sample, encode, cache.

Everything goes under ``<onboard_dir>``, laid out like a BOP models folder plus a feature cache:

    models/obj_XXXXXX.ply       the mesh in millimetres (BOP's unit, whatever was uploaded)
    models/models_info.json     diameter and symmetries (mm), written LAST: the commit point
    features/obj_XXXXXX.npz     the encoder's output (dclpose.core.feature_cache)

A crash mid-onboarding leaves at most an orphan PLY / npz, which the next onboarding of that id
overwrites; at start-up the objects listed in models_info.json are re-verified with
``FeatureCache.ensure`` (rebuilt if the encoder changed).

Several service processes may share one folder (``dclpose serve --workers N``): an onboarding holds
an exclusive ``flock`` on ``<onboard_dir>/.onboard.lock`` from choosing the id to writing
models_info.json, after reading in what the other processes committed (so ids never collide and
nothing is overwritten), and every process picks up the others' objects from models_info.json when
a request names an id it does not know or lists the objects (``OnboardStore.sync``: a ``stat``
when nothing changed).

The network is trained per object (instance-level pose): objects it never saw during training get
poses, but of lower accuracy; every answer for them says so.
"""

from __future__ import annotations

import contextlib
import logging
import os
import tempfile
import threading
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np

from dclpose.api.models import SymmetrySpec
from dclpose.core.bop.models import MM_PER_M, ModelInfo, model_path, read_models_info, write_models_info
from dclpose.core.feature_cache import FeatureCache, load_mesh_m, mesh_sha256
from dclpose.core.mesh import DIAMETER_MAX_GAP, bbox_extents, estimate_mesh_diameter_m, triangle_areas
from dclpose.core.obj import parse_obj
from dclpose.core.ply import Mesh, read_ply, write_ply
from dclpose.runtime.catalog import CatalogEntry, ObjectCatalog
from dclpose.runtime.errors import PoseError

log = logging.getLogger(__name__)

UNIT_TO_M = {"mm": 1.0 / MM_PER_M, "m": 1.0}
DIAMETER_RANGE_M = (0.001, 10.0)
#: CPU seconds the exact diameter's search may take before the certified bracket is used instead
#: (dclpose.core.mesh.approximate_mesh_diameter_m: within 0.3 %, 0.5 s for a 2M-vertex sphere, ~2 s
#: at most for 2M vertices). The search of a 2M-vertex ring or box needs ~0.1 s after its ~0.9 s
#: set-up; that of a finely tessellated sphere (every vertex on the hull) grows ~n^1.8 (100k
#: vertices: ~36 s), so this is short: check_mesh_m takes ~3 CPU seconds for a 2M-vertex sphere
#: (set-up + 1 s + bracket), ~1.2 s for a 300k one.
DIAMETER_CPU_S = 1.0
#: the most vertices an uploaded mesh may have (422 bad_mesh above it; POSE_MAX_UPLOAD_BYTES bounds
#: the parsing before this is checked). The diameter's time is bounded at any size (exact within
#: DIAMETER_CPU_S, else the bracket), so this bounds the rest: sampling, encoding, the ICP model
MAX_VERTICES = 2_000_000
UNSEEN_WARNING = {
    "code": "unseen_object",
    "message": "the network was not trained on this object: "
    "expect lower accuracy than on the objects it was trained on",
}


def parse_mesh(data: bytes, filename: str | None) -> Mesh:
    """Returns the mesh of PLY or OBJ bytes (in the file's unit); PoseError bad_mesh otherwise."""
    name = (filename or "").lower()
    is_ply = data.startswith(b"ply") or name.endswith(".ply")
    try:
        if is_ply:
            with tempfile.NamedTemporaryFile(suffix=".ply") as f:  # read_ply reads files
                f.write(data)
                f.flush()
                return replace(read_ply(f.name), texture_file=None, uv=None)  # no server-side files
        if name and not name.endswith(".obj"):
            raise ValueError(f"unsupported mesh file {filename!r}: send .ply or .obj")
        return parse_obj(data.decode("utf-8", errors="strict"))
    except UnicodeDecodeError:
        raise PoseError("bad_mesh", "the mesh is neither a PLY nor a UTF-8 OBJ file", "mesh") from None
    except ValueError as e:
        raise PoseError("bad_mesh", str(e).replace(tempfile.gettempdir(), "<upload>"), "mesh") from None


def _symmetry_info(obj_id: int, diameter_m: float, lo_m, size_m, spec: SymmetrySpec, to_m: float) -> ModelInfo:
    disc = []
    for k, s in enumerate(spec.symmetries_discrete):
        field = f"symmetries.symmetries_discrete[{k}]"
        T = np.asarray(s, np.float64)
        if T.shape != (16,) or not np.isfinite(T).all():
            raise PoseError("validation_error", "a discrete symmetry is 16 finite numbers (4x4 row-major)", field)
        T = T.reshape(4, 4)
        R = T[:3, :3]
        if not (
            np.allclose(R @ R.T, np.eye(3), atol=1e-4)
            and np.isclose(np.linalg.det(R), 1.0, atol=1e-4)
            and np.allclose(T[3], (0, 0, 0, 1))
        ):
            raise PoseError(
                "validation_error",
                "a discrete symmetry must be a rigid transform (orthonormal R, det +1, last row 0 0 0 1)",
                field,
            )
        T = T.copy()
        T[:3, 3] *= to_m
        disc.append(T)
    cont = []
    for k, c in enumerate(spec.symmetries_continuous):
        field = f"symmetries.symmetries_continuous[{k}]"
        try:
            axis = np.asarray(c["axis"], np.float64).reshape(3)
            offset = np.asarray(c.get("offset", (0, 0, 0)), np.float64).reshape(3) * to_m
        except (KeyError, TypeError, ValueError):
            raise PoseError(
                "validation_error", "a continuous symmetry is {axis: [x, y, z], offset: [x, y, z]}", field
            ) from None
        if not (np.isfinite(axis).all() and np.isfinite(offset).all() and np.linalg.norm(axis) > 0):
            raise PoseError("validation_error", "the axis must be finite and non-zero", field)
        cont.append((axis / np.linalg.norm(axis), offset))
    return ModelInfo(
        obj_id=obj_id,
        diameter_m=diameter_m,
        min_m=np.asarray(lo_m),
        size_m=np.asarray(size_m),
        symmetries_discrete=np.asarray(disc).reshape(-1, 4, 4),
        symmetries_continuous=cont,
    )


#: faces whose areas are summed at once by _has_positive_area
_AREA_CHUNK_FACES = 1 << 16


def _has_positive_area(v: np.ndarray, f: np.ndarray) -> bool:
    """Whether the faces' total area is positive, a chunk of faces at a time: a usable mesh is
    answered from its first faces (0.01 s, not 1.5 s for 4M faces). The same answer as
    ``triangle_areas(v, f).sum() > 0`` for finite vertices (areas are >= 0); with NaN ones it may say
    True where that says False, and check_mesh_m then refuses the mesh for its NaNs instead."""
    return any(triangle_areas(v, f[s : s + _AREA_CHUNK_FACES]).sum() > 0 for s in range(0, len(f), _AREA_CHUNK_FACES))


def check_mesh_m(mesh_m: Mesh, unit: str) -> tuple[float, list[dict]]:
    """Returns (diameter_m, warnings) after checking the mesh (metres) is usable.

    The diameter is exact, or (with an ``approximate_diameter`` warning) the upper end of a certified
    bracket within 0.3 % when the exact search needs over ``DIAMETER_CPU_S`` CPU seconds."""
    v, f = np.asarray(mesh_m.vertices, np.float64), mesh_m.faces
    if len(v) > MAX_VERTICES:
        raise PoseError(
            "bad_mesh", f"the mesh has {len(v):,} vertices, over the limit of {MAX_VERTICES:,}: decimate it", "mesh"
        )
    if not _has_positive_area(v, f):
        raise PoseError("bad_mesh", "the mesh has no faces with positive area (a point cloud?)", "mesh")
    if not np.isfinite(v).all():
        raise PoseError("bad_mesh", "the mesh has NaN or infinite vertices", "mesh")
    est = estimate_mesh_diameter_m(v, DIAMETER_CPU_S)
    # Exact when the search finishes within its budget, else the bracket's upper end: a proven bound,
    # never below the true diameter, so every use of the diameter as a size the object must fit in
    # (the preprocessing's outlier radius, the ICP grid margin and trim distances, the 1 mm - 10 m
    # unit check) still holds the whole object. The price: thresholds scaled by the diameter
    # (ADD(-S)'s 0.1 d in evaluations of models_info.json, the fit score's 0.05 d) are up to
    # DIAMETER_MAX_GAP (0.3 %) more lenient than exact ones would be; the lower end would make them
    # stricter but is no bound for the sizes. The network's normalisation scale moves by at most as
    # much. The approximate_diameter warning below gives the bracket.
    d = est.diameter_m
    lo, hi = DIAMETER_RANGE_M
    if not lo <= d <= hi:
        hint = (
            " (is mesh_unit 'm' for a mesh in millimetres?)" if d > hi else " (is mesh_unit 'mm' for a mesh in metres?)"
        )
        raise PoseError(
            "bad_mesh",
            f"the mesh's diameter is {d:.6g} m with mesh_unit {unit!r}, outside {lo * 1e3:g} mm - {hi:g} m{hint}",
            "mesh_unit",
        )
    warnings = [dict(UNSEEN_WARNING)]
    lo_m, size_m = bbox_extents(v)
    centre = lo_m + size_m / 2
    if np.linalg.norm(centre) > 0.1 * d:
        warnings.append(
            {
                "code": "mesh_off_centre",
                "message": f"the mesh's bounding-box centre is "
                f"{np.linalg.norm(centre) * 1e3:.1f} mm from its origin; the network expects models "
                "centred on the origin (BOP convention), so accuracy may suffer",
            }
        )
    if not est.exact:
        warnings.append(
            {
                "code": "approximate_diameter",
                "message": f"the exact diameter of these {len(v):,} vertices needs more than "
                f"{DIAMETER_CPU_S:g} CPU seconds (a finely tessellated round mesh?): diameter_mm is "
                f"the upper end of the certified bracket [{est.lower_m * 1e3:.9g}, {est.upper_m * 1e3:.9g}] "
                f"mm (relative width {est.relative_gap:.1e}, at most {DIAMETER_MAX_GAP:.1%}); decimate "
                "the mesh for an exact one",
            }
        )
    return d, warnings


class OnboardStore:
    """The onboarded objects of one service: their folder and feature cache."""

    def __init__(self, root: Path, cache: FeatureCache):
        self.root = Path(root)
        self.models_dir = self.root / "models"
        self.cache = cache
        self._lock = threading.RLock()  # this process's threads; other processes: _interprocess_lock
        self._seen: tuple[int, int, int] | None = None  # models_info.json's stat when last read
        self.on_entry = None  # called with each new entry before it is added (the engine builds its ICP model)

    @property
    def info_path(self) -> Path:
        return self.models_dir / "models_info.json"

    def _infos(self) -> dict[int, ModelInfo]:
        return read_models_info(self.info_path) if self.info_path.is_file() else {}

    def _signature(self) -> tuple[int, int, int] | None:
        """models_info.json's (inode, mtime ns, size), None while there is none: it is replaced, never
        edited in place (atomic_write_text), so a commit by any process changes the inode."""
        try:
            st = os.stat(self.info_path)
        except OSError:  # none yet (or no folder: onboarding says why when it is tried)
            return None
        return (st.st_ino, st.st_mtime_ns, st.st_size)

    @contextlib.contextmanager
    def _interprocess_lock(self) -> Iterator[None]:
        """Holds an exclusive flock on <root>/.onboard.lock (blocking): one onboarding at a time over
        every process sharing the folder. The lock goes with the file descriptor, so a process that
        dies releases it."""
        try:
            import fcntl
        except ImportError:  # not POSIX: one process per folder (the thread lock still holds)
            yield
            return
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.root / ".onboard.lock", os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:  # a read-only or missing volume: nothing can be stored there either
            log.error("onboarding folder %s unusable: %s", self.root, e)
            raise PoseError("onboarding_unavailable", f"could not store the object: {e.strerror or e}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)  # releases the lock

    def _entries(self, infos: dict[int, ModelInfo], skip=frozenset()) -> list[CatalogEntry]:
        out: list[CatalogEntry] = []
        for obj_id, info in infos.items():
            if obj_id in skip:
                continue
            mesh = model_path(self.models_dir, obj_id)
            try:
                feats, tag = self.cache.ensure(obj_id, mesh, info)
            except (OSError, ValueError) as e:
                log.error("onboarded object %d unavailable: %s", obj_id, e)
                out.append(CatalogEntry(obj_id, "onboarded", "error", None, info.diameter_m, info, str(e)))
                continue
            if tag != "ok":
                log.warning(
                    "onboarded object %d: feature cache %s", obj_id, tag, extra={"obj_id": obj_id, "cache": tag}
                )
            out.append(CatalogEntry(obj_id, "onboarded", tag, feats, feats.diameter_m, info, mesh_path=mesh))
        return out

    def load(self) -> list[CatalogEntry]:
        """Returns the onboarded objects, each verified (and rebuilt if stale) against its mesh."""
        with self._lock:
            sig = self._signature()
            try:
                infos = self._infos()
            except ValueError as e:
                log.error("onboarded objects not loaded: %s", e)
                return []
            self._seen = sig
            return self._entries(infos)

    def attach(self, catalog: ObjectCatalog) -> ObjectCatalog:
        """Makes `catalog` refresh from this folder (``sync``) before it reports an id unknown and
        when it lists its objects; returns it."""
        catalog.refresher = lambda: self.sync(catalog)
        return catalog

    def sync(self, catalog: ObjectCatalog) -> list[int]:
        """Adds to `catalog` the objects other processes onboarded into this folder since it was last
        read; returns their ids. Costs one ``stat`` when models_info.json has not changed. An id the
        catalogue already holds (an exported object, or one of this process's) is left as it is."""
        with self._lock:
            sig = self._signature()
            if sig == self._seen:
                return []
            try:
                infos = self._infos()
            except ValueError as e:  # not ours to repair here; the next change is read again
                log.error("onboarded objects not re-read: %s", e)
                return []
            self._seen = sig
            new = self._entries(infos, skip=frozenset(catalog.ids()))
            for entry in new:
                catalog.add(entry, replace=False)
            ids = [entry.obj_id for entry in new]
            if ids:
                log.info("objects onboarded by another process: %s", ids)
            return ids

    def onboard(
        self,
        catalog: ObjectCatalog,
        mesh_bytes: bytes,
        filename: str | None,
        mesh_unit: str,
        obj_id: int | None,
        symmetries: SymmetrySpec,
    ) -> tuple[CatalogEntry, list[dict]]:
        """Adds one object to the folder and the catalogue; returns (entry, warnings). Blocking."""
        mesh = parse_mesh(mesh_bytes, filename)
        to_m = UNIT_TO_M[mesh_unit]
        mesh_m = mesh.scaled(to_m)
        diameter_m, warnings = check_mesh_m(mesh_m, mesh_unit)
        with self._lock, self._interprocess_lock():
            self.sync(catalog)  # what the other processes committed: their ids are taken
            if obj_id is None:
                obj_id = max(catalog.next_id(), max(self._infos(), default=0) + 1)
            if obj_id in catalog:
                raise PoseError(
                    "object_exists", f"object {obj_id} already exists; choose another object_id", "object_id"
                )
            lo_m, size_m = bbox_extents(mesh_m.vertices)
            info = _symmetry_info(obj_id, diameter_m, lo_m, size_m, symmetries, to_m)
            try:
                self.models_dir.mkdir(parents=True, exist_ok=True)
                path = model_path(self.models_dir, obj_id)
                write_ply(path, mesh_m.vertices * MM_PER_M, mesh_m.faces, colors=mesh_m.colors)
                mesh_hash = mesh_sha256(path)
                feats = self.cache.build(obj_id, load_mesh_m(path), info, mesh_hash)
                infos = self._infos()
                infos[obj_id] = info
                write_models_info(self.info_path, infos)
                self._seen = self._signature()  # ours: nothing for sync to read back
            except ValueError as e:  # sampling or encoding refused the mesh
                raise PoseError("bad_mesh", str(e), "mesh") from None
            except OSError as e:
                log.exception("onboarding object %d failed", obj_id)
                raise PoseError("onboarding_unavailable", f"could not store the object: {e.strerror or e}") from None
            entry = CatalogEntry(obj_id, "onboarded", "ok", feats, feats.diameter_m, info, mesh_path=path)
            if self.on_entry is not None:
                self.on_entry(entry)
            catalog.add(entry)
        log.info(
            "onboarded object %d (diameter %.1f mm, %d vertices)",
            obj_id,
            diameter_m * 1e3,
            len(mesh_m.vertices),
            extra={"obj_id": obj_id},
        )
        return entry, warnings
