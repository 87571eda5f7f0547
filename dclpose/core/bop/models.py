"""BOP object models: ``models_info.json`` and ``models/obj_{obj_id:06d}.ply`` (millimetres on disk).

Everything returned is in metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from dclpose.core.bop._io import bop_json_text, load_json
from dclpose.core.fileio import atomic_write_text
from dclpose.core.ply import Mesh, read_ply
from dclpose.core.symmetry import symmetry_transformations
from dclpose.core.units import MM_PER_M  # noqa: F401 (also re-exported here)

__all__ = ["ModelInfo", "read_models_info", "write_models_info", "model_path", "load_model"]


@dataclass(frozen=True, eq=False)
class ModelInfo:
    """One ``models_info.json`` entry, in metres.

    ``symmetries_discrete``: (K, 4, 4) row-major transforms, translation in metres.
    ``symmetries_continuous``: list of ``(axis (3,), offset_m (3,))``.
    """

    obj_id: int
    diameter_m: float
    min_m: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    size_m: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    symmetries_discrete: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    symmetries_continuous: list = field(default_factory=list)

    @property
    def is_symmetric(self) -> bool:
        return len(self.symmetries_discrete) > 0 or len(self.symmetries_continuous) > 0

    @property
    def max_m(self) -> np.ndarray:
        return self.min_m + self.size_m

    def symmetry_transformations(self, max_sym_disc_step_rad: float | None = None, **kw):
        """``(R (S, 3, 3), t_m (S, 3))``, identity first; see ``dclpose.core.symmetry``."""
        return symmetry_transformations(
            self.symmetries_discrete,
            self.symmetries_continuous,
            max_sym_disc_step_rad,
            diameter_m=self.diameter_m,
            **kw,
        )


def _vec3(entry: dict, keys) -> np.ndarray:
    if not all(k in entry for k in keys):
        return np.full(3, np.nan)
    return np.array([float(entry[k]) for k in keys]) / MM_PER_M


def _parse_info(obj_id: int, e: dict, where: str) -> ModelInfo:
    if not isinstance(e, dict) or "diameter" not in e:
        raise ValueError(f"{where}: object {obj_id} has no 'diameter'")
    disc = np.zeros((0, 4, 4))
    if e.get("symmetries_discrete"):
        try:
            disc = np.array(e["symmetries_discrete"], np.float64).reshape(-1, 4, 4)
        except ValueError:
            raise ValueError(f"{where}: object {obj_id}: symmetries_discrete must be lists of 16 numbers") from None
        disc[:, :3, 3] /= MM_PER_M
    cont = []
    for s in e.get("symmetries_continuous", []) or []:
        try:
            axis = np.array(s["axis"], np.float64).reshape(3)
            offset = np.array(s.get("offset", [0, 0, 0]), np.float64).reshape(3) / MM_PER_M
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"{where}: object {obj_id}: bad symmetries_continuous entry {s!r}") from None
        cont.append((axis, offset))
    return ModelInfo(
        obj_id=obj_id,
        diameter_m=float(e["diameter"]) / MM_PER_M,
        min_m=_vec3(e, ("min_x", "min_y", "min_z")),
        size_m=_vec3(e, ("size_x", "size_y", "size_z")),
        symmetries_discrete=disc,
        symmetries_continuous=cont,
    )


def read_models_info(path) -> dict[int, ModelInfo]:
    """``models_info.json`` -> {obj_id: ModelInfo} (metres)."""
    raw = load_json(path)
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: expected a JSON object keyed by object id")
    out = {}
    for k, e in raw.items():
        try:
            obj_id = int(k)
        except ValueError:
            raise ValueError(f"{path}: object key {k!r} is not an integer") from None
        out[obj_id] = _parse_info(obj_id, e, str(path))
    return dict(sorted(out.items()))


def _mm(x) -> float:
    # Round off the float noise of the m -> mm conversion (well below a nanometre).
    return round(float(x) * MM_PER_M, 9)


def _info_json(info: ModelInfo) -> dict:
    e: dict[str, Any] = {"diameter": _mm(info.diameter_m)}
    for axis, lo, size in zip("xyz", info.min_m, info.size_m):
        if np.isfinite(lo) and np.isfinite(size):
            e[f"min_{axis}"] = _mm(lo)
            e[f"size_{axis}"] = _mm(size)
    if len(info.symmetries_discrete):
        disc = []
        for s in np.asarray(info.symmetries_discrete, np.float64).reshape(-1, 4, 4):
            s = s.copy()
            s[:3, 3] *= MM_PER_M
            disc.append([round(float(x), 9) for x in s.reshape(-1)])
        e["symmetries_discrete"] = disc
    if info.symmetries_continuous:
        e["symmetries_continuous"] = [
            {
                "axis": [float(a) for a in np.asarray(axis).reshape(3)],
                "offset": [_mm(o) for o in np.asarray(off).reshape(3)],
            }
            for axis, off in info.symmetries_continuous
        ]
    return e


def write_models_info(path, infos) -> None:
    """Writes ``models_info.json`` (millimetres) from {obj_id: ModelInfo} or an iterable."""
    items = infos.values() if isinstance(infos, dict) else infos
    content = {int(i.obj_id): _info_json(i) for i in items}
    atomic_write_text(path, bop_json_text(content))


def model_path(models_dir, obj_id: int) -> Path:
    return Path(models_dir) / f"obj_{int(obj_id):06d}.ply"


def load_model(models_dir, obj_id: int) -> Mesh:
    """Reads ``obj_{obj_id:06d}.ply`` and converts its vertices from millimetres to metres."""
    mesh = read_ply(model_path(models_dir, obj_id))
    return replace(mesh, vertices=mesh.vertices / MM_PER_M)
