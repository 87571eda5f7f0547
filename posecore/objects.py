"""The network's view of a CAD model: N_Y sampled surface points with colours, plus its metadata.

Training, export (the per-object feature cache) and the service's onboarding all call
`sample_object_model`, so the points the encoder sees are the same everywhere for a given seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from posecore.bop.models import ModelInfo, load_model, read_models_info
from posecore.imageio import read_rgb
from posecore.mesh import farthest_point_sample, sample_surface
from posecore.ply import Mesh

DENSE_SAMPLES_PER_POINT = 8  # dense area-weighted sample, then farthest points for even coverage


@dataclass(frozen=True)
class ObjectModel:
    """One object as the network and the metrics need it.

    Attributes:
        obj_id: BOP object id.
        points_m: (N_Y, 3) float64 surface points in the object frame, metres.
        colors: (N_Y, 3) float32 RGB in [0, 1].
        diameter_m: the object's diameter, metres (the normalisation scale).
        syms_R, syms_t_m: (S, 3, 3), (S, 3) symmetry transformations, identity first.
        symmetric: True if the object has any symmetry (ADD-S is its metric).
        continuous: True if a symmetry is continuous (losses use nearest-point distances).
    """

    obj_id: int
    points_m: np.ndarray
    colors: np.ndarray
    diameter_m: float
    syms_R: np.ndarray
    syms_t_m: np.ndarray
    symmetric: bool
    continuous: bool


def _texture(mesh: Mesh) -> np.ndarray | None:
    if mesh.uv is None or mesh.texture_file is None or not Path(mesh.texture_file).is_file():
        return None
    return read_rgb(mesh.texture_file)


def sample_object_model(mesh_m: Mesh, info: ModelInfo, n_points: int, seed: int = 0,
                        max_symmetries: int = 64) -> ObjectModel:
    """Returns the object's N_Y points (farthest-point subsample of a dense surface sample).

    Continuous symmetries are discretised so the transform set has at most max_symmetries
    entries (the losses and ADD-S use nearest-point distances for those anyway).
    """
    rng = np.random.default_rng(seed)
    dense, colors = sample_surface(mesh_m.vertices, mesh_m.faces, n_points * DENSE_SAMPLES_PER_POINT, rng,
                                   vertex_colors=mesh_m.colors, uv=mesh_m.uv, texture=_texture(mesh_m))
    idx = farthest_point_sample(dense, n_points, rng)
    n_disc = 1 + len(info.symmetries_discrete)
    steps = max(1, max_symmetries // n_disc)
    syms_R, syms_t = info.symmetry_transformations(2 * np.pi / steps) if info.is_symmetric else (
        np.eye(3)[None], np.zeros((1, 3)))
    return ObjectModel(
        obj_id=info.obj_id, points_m=dense[idx], colors=colors[idx].astype(np.float32),
        diameter_m=float(info.diameter_m), syms_R=np.asarray(syms_R), syms_t_m=np.asarray(syms_t),
        symmetric=bool(info.is_symmetric), continuous=len(info.symmetries_continuous) > 0)


def load_object_models(models_dir: Path, n_points: int, seed: int = 0,
                       obj_ids: list[int] | None = None) -> dict[int, ObjectModel]:
    """Returns obj_id -> ObjectModel for every object (or the given ones) of a BOP models folder."""
    models_dir = Path(models_dir)
    infos = read_models_info(models_dir / "models_info.json")
    ids = sorted(infos) if obj_ids is None else list(obj_ids)
    missing = [i for i in ids if i not in infos]
    if missing:
        raise ValueError(f"objects {missing} are not in {models_dir / 'models_info.json'}")
    return {i: sample_object_model(load_model(models_dir, i), infos[i], n_points, seed) for i in ids}
