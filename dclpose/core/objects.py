"""The network's view of a CAD model: N_Y sampled surface points with colours, plus its metadata,
and the metrics' view: the model file's vertices with the full symmetry set (``EvalModel``).

Training, export (the per-object feature cache) and the service's onboarding all call
`sample_object_model`, so the points the encoder sees are the same everywhere for a given seed.
The metrics (``dclpose.core.evaluation.pose_error_record``) score over ``ObjectModel.eval_model``:
the vertices of ``models/obj_XXXXXX.ply`` (or ``models_eval/`` where a dataset has it), as
bop_toolkit does, with bop_toolkit's symmetry set (continuous symmetries sampled so a vertex
moves at most 1 % of the diameter between samples).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from dclpose.core.bop.models import ModelInfo, load_model, model_path, read_models_info
from dclpose.core.imageio import read_rgb
from dclpose.core.mesh import farthest_point_sample, sample_surface
from dclpose.core.ply import Mesh

DENSE_SAMPLES_PER_POINT = 8  # dense area-weighted sample, then farthest points for even coverage


@dataclass(frozen=True, eq=False)
class EvalModel:
    """What the metrics score over, as bop_toolkit does (metres).

    Attributes:
        points_m: (V, 3) float64 vertices of the model file, object frame, metres.
        syms_R, syms_t_m: (S, 3, 3), (S, 3) bop_toolkit's symmetry set, identity first
            (``get_symmetry_transformations`` with max_sym_disc_step 0.01 for continuous ones).
        disc_R: (K, 3, 3) the discrete symmetry rotations, identity first (no continuous ones).
        axes: (C, 3) unit axes of the continuous symmetries, object frame (C = 0: none).
    """

    points_m: np.ndarray
    syms_R: np.ndarray
    syms_t_m: np.ndarray
    disc_R: np.ndarray
    axes: np.ndarray

    @cached_property
    def probe_idx(self) -> np.ndarray:
        """Vertex indices bounding MSSD / MSPD from below (``dclpose.core.metrics.probe_indices``)."""
        from dclpose.core.metrics import probe_indices

        return probe_indices(self.points_m)


def make_eval_model(vertices_m: np.ndarray, info: ModelInfo) -> EvalModel:
    """Returns the metrics' view of an object: its vertices (metres) and bop_toolkit's symmetries."""
    pts = np.asarray(vertices_m, np.float64).reshape(-1, 3)
    if len(pts) == 0:
        raise ValueError(f"object {info.obj_id}: the model has no vertices")
    syms_R, syms_t = info.symmetry_transformations()  # bop_toolkit's default step (1 % of d)
    disc = np.asarray(info.symmetries_discrete, np.float64).reshape(-1, 4, 4)[:, :3, :3]
    axes = np.array([a / np.linalg.norm(a) for a, _ in info.symmetries_continuous]).reshape(-1, 3)
    return EvalModel(
        points_m=pts,
        syms_R=np.asarray(syms_R),
        syms_t_m=np.asarray(syms_t),
        disc_R=np.concatenate([np.eye(3)[None], disc]),
        axes=axes,
    )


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
        eval_model: what the metrics score over (the model file's vertices, bop_toolkit's symmetry
            set); None for a model built without it (the metrics then fall back to points_m).
    """

    obj_id: int
    points_m: np.ndarray
    colors: np.ndarray
    diameter_m: float
    syms_R: np.ndarray
    syms_t_m: np.ndarray
    symmetric: bool
    continuous: bool
    eval_model: EvalModel | None = None

    @property
    def eval_points_m(self) -> np.ndarray:
        """(V, 3) the points ADD, ADD-S, MSSD and MSPD are scored over, metres: the model file's
        vertices (``eval_model``), else the N_Y sampled points."""
        return self.points_m if self.eval_model is None else self.eval_model.points_m


def _texture(mesh: Mesh) -> np.ndarray | None:
    if mesh.uv is None or mesh.texture_file is None or not Path(mesh.texture_file).is_file():
        return None
    return read_rgb(mesh.texture_file)


def sample_object_model(
    mesh_m: Mesh,
    info: ModelInfo,
    n_points: int,
    seed: int = 0,
    max_symmetries: int = 64,
    eval_vertices_m: np.ndarray | None = None,
) -> ObjectModel:
    """Returns the object's N_Y points (farthest-point subsample of a dense surface sample).

    Continuous symmetries are discretised so the transform set has at most max_symmetries
    entries (the losses use nearest-point distances for those anyway). ``eval_model`` holds the
    mesh's vertices (or ``eval_vertices_m``, e.g. a ``models_eval`` file's) for the metrics.
    """
    rng = np.random.default_rng(seed)
    dense, colors = sample_surface(
        mesh_m.vertices,
        mesh_m.faces,
        n_points * DENSE_SAMPLES_PER_POINT,
        rng,
        vertex_colors=mesh_m.colors,
        uv=mesh_m.uv,
        texture=_texture(mesh_m),
    )
    idx = farthest_point_sample(dense, n_points, rng)
    n_disc = 1 + len(info.symmetries_discrete)
    steps = max(1, max_symmetries // n_disc)
    syms_R, syms_t = (
        info.symmetry_transformations(2 * np.pi / steps) if info.is_symmetric else (np.eye(3)[None], np.zeros((1, 3)))
    )
    return ObjectModel(
        obj_id=info.obj_id,
        points_m=dense[idx],
        colors=colors[idx].astype(np.float32),
        diameter_m=float(info.diameter_m),
        syms_R=np.asarray(syms_R),
        syms_t_m=np.asarray(syms_t),
        symmetric=bool(info.is_symmetric),
        continuous=len(info.symmetries_continuous) > 0,
        eval_model=make_eval_model(mesh_m.vertices if eval_vertices_m is None else eval_vertices_m, info),
    )


def eval_models_dir(models_dir: Path) -> Path:
    """Returns the folder whose vertices the metrics use: the sibling ``models_eval/`` of a BOP
    dataset where it exists (bop_toolkit scores over those), else ``models_dir`` itself."""
    models_dir = Path(models_dir)
    sibling = models_dir.parent / "models_eval"
    return sibling if models_dir.name == "models" and sibling.is_dir() else models_dir


def load_object_models(
    models_dir: Path, n_points: int, seed: int = 0, obj_ids: list[int] | None = None, eval_dir: Path | None = None
) -> dict[int, ObjectModel]:
    """Returns obj_id -> ObjectModel for every object (or the given ones) of a BOP models folder.

    The network's points are sampled from ``models_dir``; the metrics' vertices (``eval_model``)
    are those of ``eval_dir`` (default :func:`eval_models_dir`, where a missing file falls back to
    ``models_dir``'s), converted from mm to metres.
    """
    models_dir = Path(models_dir)
    infos = read_models_info(models_dir / "models_info.json")
    ids = sorted(infos) if obj_ids is None else list(obj_ids)
    missing = [i for i in ids if i not in infos]
    if missing:
        raise ValueError(f"objects {missing} are not in {models_dir / 'models_info.json'}")
    auto = eval_dir is None
    eval_dir = eval_models_dir(models_dir) if eval_dir is None else Path(eval_dir)
    out = {}
    for i in ids:
        mesh = load_model(models_dir, i)
        same = eval_dir == models_dir or (auto and not model_path(eval_dir, i).is_file())
        eval_v = None if same else load_model(eval_dir, i).vertices
        out[i] = sample_object_model(mesh, infos[i], n_points, seed, eval_vertices_m=eval_v)
    return out
