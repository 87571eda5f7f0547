"""The objects the service can estimate: their cached features, metadata and cache status.

Entries come from the artefact folder's feature cache (``source="export"``) or from onboarding
(``source="onboarded"``). An object whose cache entry could not be verified or rebuilt stays listed
with ``available=False`` and its cache status, so a bad file is visible instead of silently gone.

Each available entry also has its ICP model (``dclpose.core.icp``), built once (``icp_model``: the
engine builds every entry's at load, onboarding at once) and kept in memory: from the object's mesh
where the entry knows it (``mesh_path``) and the mesh is the one its features were made from,
otherwise from the cached feature points alone.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dclpose.core.bop.models import MM_PER_M, ModelInfo
from dclpose.core.feature_cache import ObjectFeatures, load_mesh_m, mesh_sha256
from dclpose.core.fit import fit_threshold_m, median_spacing_m
from dclpose.core.icp import IcpModel, build_icp_model, build_icp_model_from_points
from dclpose.runtime.errors import PoseError

log = logging.getLogger(__name__)
_ICP_LOCK = threading.Lock()


@dataclass(frozen=True, eq=False)
class CatalogEntry:
    """One object: its features (None when unavailable) and what the API reports about it."""

    obj_id: int
    source: str  # "export" | "onboarded"
    cache_status: str  # "ok" | "rebuilt:<reason>" | the failing status
    features: ObjectFeatures | None
    diameter_m: float
    info: ModelInfo | None = None  # declared symmetries, where known
    detail: str = ""  # why an entry is unavailable
    mesh_path: Path | None = None  # the BOP mesh (mm) the features were made from, where known (ICP)
    points_norm: np.ndarray = field(init=False, repr=False)
    spacing_m: float = field(init=False)

    def __post_init__(self):
        f = self.features
        object.__setattr__(self, "points_norm", None if f is None else f.points_norm)
        object.__setattr__(self, "spacing_m", 0.0 if f is None else median_spacing_m(f.points_m))

    @property
    def available(self) -> bool:
        return self.features is not None

    def require_features(self) -> ObjectFeatures:
        """Returns the features of an available entry (callers check ``available`` first)."""
        if self.features is None:
            raise ValueError(f"object {self.obj_id} is unavailable ({self.cache_status})")
        return self.features

    def icp_model(self) -> IcpModel | None:
        """Returns the object's ICP model (None if unavailable), built on the first call and kept."""
        if self.features is None:
            return None
        model = self.__dict__.get("_icp")
        if model is None:
            with _ICP_LOCK:
                model = self.__dict__.get("_icp")
                if model is None:
                    model = self._build_icp()
                    object.__setattr__(self, "_icp", model)
        return model

    def _build_icp(self) -> IcpModel:
        f = self.require_features()
        mesh = self.mesh_path
        if mesh is not None and Path(mesh).is_file():
            try:
                if mesh_sha256(mesh) == f.mesh_sha256:
                    m = load_mesh_m(mesh)
                    model = build_icp_model(m.vertices, m.faces, self.diameter_m)
                    log.info(
                        "object %d: ICP model from its mesh, %d points, %.1f MB, %.0f ms",
                        self.obj_id,
                        len(model.points),
                        model.nbytes / 1e6,
                        model.build_s * 1e3,
                        extra={"obj_id": self.obj_id},
                    )
                    return model
                log.warning(
                    "object %d: %s is not the mesh its features were made from: ICP uses the cached points",
                    self.obj_id,
                    mesh,
                    extra={"obj_id": self.obj_id},
                )
            except (OSError, ValueError) as e:
                log.warning(
                    "object %d: no ICP model from %s (%s): ICP uses the cached points",
                    self.obj_id,
                    mesh,
                    e,
                    extra={"obj_id": self.obj_id},
                )
        return build_icp_model_from_points(f.points_m, self.diameter_m)

    def fit_threshold_m(self) -> float:
        """Returns 0.05 x diameter, raised to the model points' spacing when that is coarser."""
        return fit_threshold_m(self.diameter_m, self.spacing_m)

    def describe(self) -> dict:
        """Returns the ObjectInfo body of GET /v1/objects/{id}."""
        f = self.features
        symmetries = None
        if self.info is not None:
            disc = []
            for s in np.asarray(self.info.symmetries_discrete, np.float64).reshape(-1, 4, 4):
                s = s.copy()
                s[:3, 3] *= MM_PER_M
                disc.append([round(float(x), 9) for x in s.reshape(-1)])
            cont = [
                {
                    "axis": [float(a) for a in np.asarray(axis).reshape(3)],
                    "offset_mm": [round(float(o) * MM_PER_M, 9) for o in np.asarray(off).reshape(3)],
                }
                for axis, off in self.info.symmetries_continuous
            ]
            symmetries = {"discrete": disc, "continuous": cont}
        return {
            "object_id": self.obj_id,
            "diameter_mm": round(self.diameter_m * MM_PER_M, 6),
            "symmetric": bool(f.symmetric) if f is not None else bool(self.info and self.info.is_symmetric),
            "continuous_symmetry": bool(f.continuous)
            if f is not None
            else bool(self.info and self.info.symmetries_continuous),
            "symmetries": symmetries,
            "n_symmetry_transforms": 0 if f is None else int(len(f.syms_R)),
            "n_points": 0 if f is None else int(f.n_points),
            "source": self.source,
            "cache_status": self.cache_status,
            "available": self.available,
            "mesh_sha256": None if f is None else f.mesh_sha256,
        }


class ObjectCatalog:
    """obj_id -> CatalogEntry, safe to read while onboarding adds entries.

    ``refresher`` (None, or a callable that adds entries: the onboarding folder's ``sync``, where
    other processes onboard into the same folder) runs before an id is reported unknown and on
    ``refresh()``.
    """

    def __init__(self, entries: list[CatalogEntry] | None = None, refresher: Callable[[], object] | None = None):
        self._lock = threading.Lock()
        self._entries: dict[int, CatalogEntry] = {}
        self.refresher = refresher
        for e in entries or []:
            self._entries[e.obj_id] = e

    def refresh(self) -> None:
        """Picks up entries added elsewhere (the refresher's), if there is a refresher."""
        if self.refresher is not None:
            self.refresher()

    def __contains__(self, obj_id: int) -> bool:
        return obj_id in self._entries

    def __len__(self) -> int:
        return len(self._entries)

    def ids(self) -> list[int]:
        return sorted(self._entries)

    def entries(self) -> list[CatalogEntry]:
        with self._lock:
            return [self._entries[i] for i in sorted(self._entries)]

    def get(self, obj_id: int, field_name: str | None = None) -> CatalogEntry:
        """Returns the entry; PoseError unknown_object if there is none (after a refresh)."""
        e = self._entries.get(int(obj_id))
        if e is None and self.refresher is not None:
            self.refresher()
            e = self._entries.get(int(obj_id))
        if e is None:
            raise PoseError(
                "unknown_object",
                f"object {obj_id} is not in the catalogue (known: {self.ids()}); onboard it with POST /v1/objects",
                field_name,
            )
        return e

    def usable(self, obj_id: int, field_name: str | None = None) -> CatalogEntry:
        """Returns an available entry; PoseError unknown_object / object_unavailable otherwise."""
        e = self.get(obj_id, field_name)
        if not e.available:
            raise PoseError(
                "object_unavailable",
                f"object {obj_id} has no usable feature cache ({e.cache_status}): {e.detail}",
                field_name,
            )
        return e

    def add(self, entry: CatalogEntry, replace: bool = False) -> None:
        with self._lock:
            if entry.obj_id in self._entries and not replace:
                raise PoseError("object_exists", f"object {entry.obj_id} already exists")
            self._entries[entry.obj_id] = entry

    def next_id(self) -> int:
        with self._lock:
            return max(self._entries, default=0) + 1
