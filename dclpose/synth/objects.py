"""The demo object set: 8 meshes that ship in pybullet_data, at real-world sizes.

Each object is prepared once per dataset: loaded, rotated so a symmetry axis (if any) is z,
scaled to its real size, centred on its bounding-box centre (the BOP convention), and written
from the SAME surface: an OBJ in metres that pybullet renders (with its texture, if any), next
to it the same mesh as a PLY in millimetres (``models_sim/obj_X/obj_X.ply``, for the generator's
silhouettes), and the BOP PLY in millimetres with vertex colours, re-triangulated with dense,
near-uniform vertices (no edge longer than MODEL_MAX_EDGE_M = 3 mm: 7,500-28,500 vertices per
demo object) so that vertex-based metrics (ADD, ADD-S, MSSD, MSPD over the model's vertices, as
bop_toolkit scores them) weigh the whole surface evenly. The subdivision keeps the original
vertices and puts every new one on an original triangle (colours interpolated linearly), so the
surface, the diameter and the bounding box are unchanged. The pybullet body's link frame is the
model frame (visual and collision frames are identity, inertial frame at the origin), so the body
pose pybullet reports is the ground-truth model pose, with no centre-of-mass offset to undo.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet_data
import trimesh

from dclpose.core.bop.models import ModelInfo, write_models_info
from dclpose.core.mesh import mesh_diameter, subdivide_to_edge_length, weld_vertices
from dclpose.core.ply import write_ply

DATA = Path(pybullet_data.getDataPath())
#: the longest triangle edge of the BOP models (models/obj_*.ply), metres
MODEL_MAX_EDGE_M = 0.003


@dataclass(frozen=True)
class DemoObject:
    """One object of the demo set.

    Attributes:
        obj_id: BOP object id (1-based).
        name: a short human name.
        source: mesh file in pybullet_data, or "cylinder" for a procedural can.
        size_m: the target length of the longest bounding-box side, metres.
        color_rgb: uniform colour (0..1) where the mesh has no texture.
        axis_to_z: rotation (axis-angle, radians) applied first, to bring a symmetry axis to z.
        symmetry: "none", "continuous_z" (plus a 180° flip about x), "box" (180° about x, y, z), or
            "cyclic4_y" (90°, 180°, 270° about y: the uniformly coloured 2x2 lego brick, whose outer
            surface these turns keep within 3.4 mm, 2.8 % of its diameter; tests/test_synth.py).
    """

    obj_id: int
    name: str
    source: str
    size_m: float
    color_rgb: tuple[float, float, float] | None = None
    axis_to_z: tuple[float, float, float] = (0.0, 0.0, 0.0)
    symmetry: str = "none"


DEMO_OBJECTS: tuple[DemoObject, ...] = (
    DemoObject(1, "duck", "duck.obj", 0.12),
    DemoObject(2, "teddy", "teddy2_VHACD_CHs.obj", 0.16, (0.55, 0.35, 0.2)),
    DemoObject(3, "mug", "objects/mug.obj", 0.12, (0.2, 0.45, 0.85)),
    DemoObject(4, "lego", "lego/lego.obj", 0.08, (0.9, 0.15, 0.1), symmetry="cyclic4_y"),
    DemoObject(5, "jenga", "jenga/jenga.obj", 0.15, (0.85, 0.7, 0.45), symmetry="box"),
    DemoObject(6, "bunny", "bunny.obj", 0.14, (0.75, 0.75, 0.7)),
    DemoObject(7, "can", "cylinder", 0.12, (0.8, 0.1, 0.15), symmetry="continuous_z"),
    DemoObject(
        8,
        "torus",
        "torus/torus_textured.obj",
        0.2,
        (0.3, 0.7, 0.3),
        axis_to_z=(np.pi / 2, 0.0, 0.0),
        symmetry="continuous_z",
    ),
)

# jenga's source cube is scaled per axis to a real block (15 x 5 x 3 cm) before the uniform size.
_ANISOTROPIC = {"jenga": (0.15, 0.05, 0.03)}


def _load_source(obj: DemoObject) -> trimesh.Trimesh:
    if obj.source == "cylinder":
        return trimesh.creation.cylinder(radius=0.033, height=0.12, sections=64)
    mesh = trimesh.load(DATA / obj.source, force="mesh", process=False)
    if not isinstance(mesh, trimesh.Trimesh):  # force="mesh" concatenates a scene into one Trimesh
        raise TypeError(f"{obj.source} did not load as one mesh (got {type(mesh).__name__})")
    if obj.name in _ANISOTROPIC:
        mesh.apply_scale(_ANISOTROPIC[obj.name])
    if obj.color_rgb is not None:  # uniform colour: drop any texture so OBJ and PLY agree
        mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    return mesh


def prepare_mesh(obj: DemoObject) -> trimesh.Trimesh:
    """Returns the object's mesh in its model frame, metres, with its colours or texture."""
    mesh = _load_source(obj)
    angle = float(np.linalg.norm(obj.axis_to_z))
    if angle > 0:
        mesh.apply_transform(trimesh.transformations.rotation_matrix(angle, np.asarray(obj.axis_to_z) / angle))
    lo, hi = mesh.bounds
    mesh.apply_translation(-(lo + hi) / 2.0)
    mesh.apply_scale(obj.size_m / float(np.max(hi - lo)))
    if obj.color_rgb is not None:
        rgba = np.array([*obj.color_rgb, 1.0]) * 255
        mesh.visual = trimesh.visual.ColorVisuals(
            mesh, vertex_colors=np.tile(rgba, (len(mesh.vertices), 1)).astype(np.uint8)
        )
    return mesh


def vertex_colors_rgb(mesh: trimesh.Trimesh) -> np.ndarray:
    """Returns (V, 3) uint8 vertex colours, baked from the texture where the mesh has one."""
    visual = mesh.visual
    if isinstance(visual, trimesh.visual.TextureVisuals):
        return np.asarray(visual.to_color().vertex_colors)[:, :3].astype(np.uint8)
    if visual is None:
        raise ValueError("the mesh has no visual (colours or texture)")
    return np.asarray(visual.vertex_colors)[:, :3].astype(np.uint8)


def dense_model(mesh: trimesh.Trimesh, max_edge_m: float = MODEL_MAX_EDGE_M):
    """Returns the BOP model of a prepared mesh: (vertices_m (V, 3), faces (F, 3), normals (V, 3),
    colours (V, 3) uint8), re-triangulated so no edge is longer than ``max_edge_m`` (metres).

    ``dclpose.core.mesh.subdivide_to_edge_length`` keeps the surface and the original vertices
    (first); colours are interpolated linearly and rounded once; vertices that then coincide in
    position and colour (copies at texture seams and split-normal corners) are merged; normals
    are the area-weighted face normals of the new mesh (trimesh's vertex normals).
    """
    v, f, attrs = subdivide_to_edge_length(
        np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces), max_edge_m, {"colors": vertex_colors_rgb(mesh)}
    )
    colors = np.clip(np.round(attrs["colors"]), 0, 255).astype(np.uint8)
    v, f, attrs, _ = weld_vertices(v, f, {"colors": colors})
    normals = np.asarray(trimesh.Trimesh(v, f, process=False).vertex_normals)
    return v, f, normals, attrs["colors"]


def symmetries_mm(obj: DemoObject) -> tuple[list[np.ndarray], list[tuple[np.ndarray, np.ndarray]]]:
    """Returns (discrete 4x4 transforms in mm, continuous (axis, offset_mm)) as BOP declares them."""

    def rot(axis: int) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = np.diag([-1.0 if i != axis else 1.0 for i in range(3)])
        return T

    if obj.symmetry == "box":
        return [rot(0), rot(1), rot(2)], []
    if obj.symmetry == "continuous_z":
        return [rot(0)], [(np.array([0.0, 0.0, 1.0]), np.zeros(3))]
    if obj.symmetry == "cyclic4_y":
        turns = []
        for k in (1, 2, 3):
            c, s = np.cos(k * np.pi / 2), np.sin(k * np.pi / 2)
            T = np.eye(4)
            T[:3, :3] = np.round([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
            turns.append(T)
        return turns, []
    if obj.symmetry != "none":
        raise ValueError(f"unknown symmetry {obj.symmetry!r} for {obj.name}")
    return [], []


def write_demo_models(
    dataset_root: Path, objects: tuple[DemoObject, ...] = DEMO_OBJECTS, max_edge_m: float = MODEL_MAX_EDGE_M
) -> dict[int, Path]:
    """Writes models/ (dense BOP PLY in mm + models_info.json) and models_sim/ (per object the
    OBJ in metres pybullet renders and the same mesh as a PLY in mm, ``obj_X/obj_X.ply``).

    models_info.json (diameter, bounding box, symmetries) is computed from the prepared mesh, which
    the dense PLY's surface equals. Rewriting the models of an existing dataset (``python -m
    dclpose.synth.cli --out D --models-only``) changes models/ only: the OBJ and its PLY are the same.

    Returns:
        obj_id -> the OBJ file pybullet should load for that object.
    """
    models_dir = Path(dataset_root) / "models"
    sim_dir = Path(dataset_root) / "models_sim"
    models_dir.mkdir(parents=True, exist_ok=True)
    sim_dir.mkdir(parents=True, exist_ok=True)
    infos, sim_paths = {}, {}
    for obj in objects:
        mesh = prepare_mesh(obj)
        vertices_m = np.asarray(mesh.vertices, np.float64)
        sim_path = sim_dir / f"obj_{obj.obj_id:06d}" / f"obj_{obj.obj_id:06d}.obj"
        sim_path.parent.mkdir(exist_ok=True)
        write_ply(
            sim_path.with_suffix(".ply"),
            vertices_m * 1000.0,
            np.asarray(mesh.faces),
            normals=np.asarray(mesh.vertex_normals),
            colors=vertex_colors_rgb(mesh),
        )
        mesh.export(sim_path, include_texture=True)
        dense_v, dense_f, dense_n, dense_c = dense_model(mesh, max_edge_m)
        write_ply(models_dir / f"obj_{obj.obj_id:06d}.ply", dense_v * 1000.0, dense_f, normals=dense_n, colors=dense_c)
        sim_paths[obj.obj_id] = sim_path
        lo, hi = vertices_m.min(0), vertices_m.max(0)
        disc, cont = symmetries_mm(obj)
        infos[obj.obj_id] = ModelInfo(
            obj_id=obj.obj_id,
            diameter_m=mesh_diameter(vertices_m),
            min_m=lo,
            size_m=hi - lo,
            symmetries_discrete=np.array([_mm_to_m(T) for T in disc]).reshape(-1, 4, 4),
            symmetries_continuous=[(a, o / 1000.0) for a, o in cont],
        )
    write_models_info(models_dir / "models_info.json", infos)
    return sim_paths


def _mm_to_m(T_mm: np.ndarray) -> np.ndarray:
    T = np.array(T_mm, np.float64)
    T[:3, 3] /= 1000.0
    return T


def rewrite_models(dataset_root: Path, obj_ids: list[int] | None = None) -> dict:
    """(Re)writes models/ and models_sim/ of a dataset without rendering; returns a summary.

    The objects are ``obj_ids``, else those the dataset's models_info.json lists, else all demo
    objects. Scenes are not touched: their ground truth refers to the same surfaces.
    """
    info_path = Path(dataset_root) / "models" / "models_info.json"
    if obj_ids is None and info_path.is_file():
        from dclpose.core.bop.models import read_models_info

        obj_ids = sorted(read_models_info(info_path))
    objects = tuple(o for o in DEMO_OBJECTS if obj_ids is None or o.obj_id in obj_ids)
    unknown = sorted(set(obj_ids or ()) - {o.obj_id for o in objects})
    if unknown or not objects:
        raise ValueError(f"no demo object has the id(s) {unknown or obj_ids}")
    write_demo_models(Path(dataset_root), objects)
    from dclpose.core.bop.models import load_model

    return {
        "models_written": [o.obj_id for o in objects],
        "max_edge_mm": MODEL_MAX_EDGE_M * 1000.0,
        "vertices": {o.obj_id: len(load_model(Path(dataset_root) / "models", o.obj_id).vertices) for o in objects},
    }
