"""Onboarding a CAD model at run time: parse, check units and size, sample, encode, cache.

Everything goes under ``<onboard_dir>``, laid out like a BOP models folder plus a feature cache:

    models/obj_XXXXXX.ply       the mesh in millimetres (BOP's unit, whatever was uploaded)
    models/models_info.json     diameter and symmetries (mm), written LAST: the commit point
    features/obj_XXXXXX.npz     the encoder's output (dclpose.core.feature_cache)

A crash mid-onboarding leaves at most an orphan PLY / npz, which the next onboarding of that id
overwrites; at start-up the objects listed in models_info.json are re-verified with
``FeatureCache.ensure`` (rebuilt if the encoder changed).

The network is trained per object (instance-level pose): objects it never saw during training get
poses, but of lower accuracy; every answer for them says so.
"""

from __future__ import annotations

import logging
import tempfile
import threading
from dataclasses import replace
from pathlib import Path

import numpy as np

from dclpose.api.models import SymmetrySpec
from dclpose.core.bop.models import MM_PER_M, ModelInfo, model_path, read_models_info, write_models_info
from dclpose.core.feature_cache import FeatureCache, load_mesh_m, mesh_sha256
from dclpose.core.mesh import bbox_extents, mesh_diameter, triangle_areas
from dclpose.core.obj import parse_obj
from dclpose.core.ply import Mesh, read_ply, write_ply
from dclpose.core.spatial import DiameterBudgetExceeded
from dclpose.runtime.catalog import CatalogEntry, ObjectCatalog
from dclpose.runtime.errors import PoseError

log = logging.getLogger(__name__)

UNIT_TO_M = {"mm": 1.0 / MM_PER_M, "m": 1.0}
DIAMETER_RANGE_M = (0.001, 10.0)
#: CPU seconds the exact diameter may take (a 30k-vertex tessellated sphere: ~4 s; a 300k ring: ~1 s)
DIAMETER_CPU_S = 20.0
MAX_VERTICES = 500_000  # the exact diameter of a finely tessellated sphere grows ~n^1.8 (100k: ~36 s)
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


def check_mesh_m(mesh_m: Mesh, unit: str) -> tuple[float, list[dict]]:
    """Returns (diameter_m, warnings) after checking the mesh (metres) is usable."""
    v, f = mesh_m.vertices, mesh_m.faces
    if len(v) > MAX_VERTICES:
        raise PoseError("bad_mesh", f"the mesh has {len(v)} vertices, over {MAX_VERTICES}", "mesh")
    if len(f) == 0 or not triangle_areas(v, f).sum() > 0:
        raise PoseError("bad_mesh", "the mesh has no faces with positive area (a point cloud?)", "mesh")
    if not np.isfinite(v).all():
        raise PoseError("bad_mesh", "the mesh has NaN or infinite vertices", "mesh")
    try:
        d = mesh_diameter(v, DIAMETER_CPU_S)
    except DiameterBudgetExceeded:
        raise PoseError(
            "bad_mesh",
            f"the mesh's exact diameter needs more than {DIAMETER_CPU_S:g} CPU seconds "
            f"({len(v)} vertices, nearly all on its convex hull, e.g. a finely tessellated "
            "sphere): decimate it",
            "mesh",
        ) from None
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
    return d, warnings


class OnboardStore:
    """The onboarded objects of one service: their folder and feature cache."""

    def __init__(self, root: Path, cache: FeatureCache):
        self.root = Path(root)
        self.models_dir = self.root / "models"
        self.cache = cache
        self._lock = threading.Lock()
        self.on_entry = None  # called with each new entry before it is added (the engine builds its ICP model)

    @property
    def info_path(self) -> Path:
        return self.models_dir / "models_info.json"

    def _infos(self) -> dict[int, ModelInfo]:
        return read_models_info(self.info_path) if self.info_path.is_file() else {}

    def load(self) -> list[CatalogEntry]:
        """Returns the onboarded objects, each verified (and rebuilt if stale) against its mesh."""
        out: list[CatalogEntry] = []
        try:
            infos = self._infos()
        except ValueError as e:
            log.error("onboarded objects not loaded: %s", e)
            return out
        for obj_id, info in infos.items():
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
        with self._lock:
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
