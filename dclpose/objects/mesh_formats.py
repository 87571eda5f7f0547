"""Mesh files of your own objects -> the project's :class:`~dclpose.core.ply.Mesh`, in metres.

``load_mesh(path, unit)`` reads PLY (ascii or binary, :func:`dclpose.core.ply.read_ply`, numpy
only), OBJ (with or without an MTL and textures), STL and glTF / GLB (these through trimesh, the
``train`` extra, imported only when such a file is read; without it an OBJ is read by
:func:`dclpose.core.obj.read_obj`: geometry and ``v x y z r g b`` colours, no materials).
``read_mesh`` does the same and also says where the colours came from and what went wrong on the
way (``LoadedMesh``).

Colours. Every mesh returned has per-vertex colours (``Mesh.colors``, (V, 3) uint8); a textured
one also has per-vertex ``uv`` and, where the image is a file, ``texture_file``, which
:func:`dclpose.core.mesh.sample_surface` looks up (bilinear) in preference to the vertex colours:

====================  ===========================================================================
format                colours (``LoadedMesh.color_source``)
====================  ===========================================================================
PLY                   ``vertex``: its red/green/blue; ``texture``: a ``comment TextureFile`` with
                      per-vertex uv (vertex colours baked from the image if the file has none);
                      otherwise ``uniform`` (:data:`DEFAULT_COLOR`)
OBJ                   ``vertex``: ``v x y z r g b``; ``texture``: one material with ``map_Kd``
                      (uv per vertex, vertices split at uv seams); ``material``: the ``Kd`` of the
                      materials without a texture; several textures: ``texture-baked`` (each
                      texture sampled at the vertices' uv into vertex colours); no MTL: ``uniform``
STL                   ``uniform`` (:data:`DEFAULT_COLOR`): STL has no colours
glTF / GLB            ``texture``: the base colour texture (times ``baseColorFactor``); it is an
                      image inside the file, so ``texture_file`` is set only when a
                      ``texture_dir`` is given (the image is written there as PNG), else
                      ``texture-baked``; ``material``: ``baseColorFactor``; ``vertex``: COLOR_0
====================  ===========================================================================

A texture that is referenced but missing (or unreadable) is a warning, not an error: the mesh gets
its material's colour (or the uniform one) and ``LoadedMesh.warnings`` says which file was
missing. Normals in the files are dropped (OBJ and glTF index them per face corner; nothing
downstream needs them). Scenes (glTF nodes, OBJ groups) are flattened with their node transforms.

Errors: :class:`MeshLoadError` (a ``ValueError``) naming the file and the reason, for a missing,
unreadable or unsupported file, one without triangles (a point cloud, lines), with NaN or infinite
vertices, face indices out of range, or no face of positive area.

``normalize_mesh`` centres a metric mesh on its bounding-box centre (as BOP models are), welds
duplicate vertices and checks the size is plausible for the unit it was declared in
(:class:`MeshSizeError`: "150 m across with unit 'm': is it in millimetres?").
"""

from __future__ import annotations

import importlib.util
import json
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from dclpose.core.mesh import _texture_lookup, bbox_extents, triangle_areas, weld_vertices
from dclpose.core.obj import read_obj
from dclpose.core.ply import Mesh, read_ply
from dclpose.core.units import MM_PER_M

__all__ = [
    "DEFAULT_COLOR",
    "PLAUSIBLE_SIZE_M",
    "SUPPORTED_SUFFIXES",
    "UNIT_TO_M",
    "LoadedMesh",
    "MeshFormatWarning",
    "MeshLoadError",
    "MeshSizeError",
    "Normalization",
    "check_size",
    "load_mesh",
    "normalize_mesh",
    "read_mesh",
]

Unit = Literal["mm", "m"]
UNIT_TO_M: dict[str, float] = {"mm": 1.0 / MM_PER_M, "m": 1.0}
SUPPORTED_SUFFIXES = (".ply", ".obj", ".stl", ".glb", ".gltf")
#: the colour of a mesh whose file has none (STL, an OBJ without MTL, an uncoloured PLY): mid grey,
#: as :func:`dclpose.core.mesh.sample_surface` uses for a mesh without colours (0.5 ~ 128 / 255)
DEFAULT_COLOR = (128, 128, 128)
#: plausible bounding-box diagonals of an object for 6D pose, metres (a coin .. a large box)
PLAUSIBLE_SIZE_M = (0.005, 2.0)

_TRIMESH_HINT = "reading {fmt} files needs trimesh (the `train` extra: pip install 'dclpose[train]')"


class MeshLoadError(ValueError):
    """A mesh file that cannot be used; ``path`` and ``reason`` are kept for the caller."""

    def __init__(self, path, reason: str):
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"cannot load mesh {self.path}: {reason}")


class MeshSizeError(ValueError):
    """A mesh whose size does not fit the unit it was declared in (a hint says which unit would)."""


class MeshFormatWarning(UserWarning):
    """Something was dropped while reading a mesh (a missing texture, an unknown material)."""


@dataclass(frozen=True, eq=False)
class LoadedMesh:
    """A mesh file read into metres, with what it took.

    Attributes:
        mesh: the mesh, metres; ``colors`` always set, ``uv`` (+ ``texture_file``) when textured.
        path: the file read.
        format: ``ply``, ``obj``, ``stl``, ``gltf`` or ``glb``.
        unit: the unit the file was declared in (``mm`` or ``m``).
        color_source: ``vertex``, ``texture``, ``texture-baked``, ``material``, ``uniform`` or
            ``mixed`` (several parts with different kinds).
        texture: (H, W, 3) uint8 the image ``mesh.uv`` indexes (also when it has no file), or None.
        warnings: what was dropped or replaced, one sentence each.
        n_welded: duplicate vertices merged (same position, colour and uv).
    """

    mesh: Mesh
    path: Path
    format: str
    unit: str
    color_source: str
    texture: np.ndarray | None = None
    warnings: tuple[str, ...] = ()
    n_welded: int = 0


@dataclass(frozen=True, eq=False)
class Normalization:
    """What :func:`normalize_mesh` did.

    Attributes:
        offset_m: (3,) added to every vertex (minus the old bounding-box centre), metres.
        size_m: (3,) the bounding-box size, metres.
        diagonal_m: the bounding-box diagonal, metres (diameter <= diagonal <= sqrt(3) diameter).
        n_welded: duplicate vertices merged.
    """

    offset_m: np.ndarray
    size_m: np.ndarray
    diagonal_m: float
    n_welded: int

    @property
    def offset_mm(self) -> np.ndarray:
        return self.offset_m * MM_PER_M


# ----------------------------------------------------------------------------- checks and helpers
def _unit_scale(unit: str) -> float:
    if unit not in UNIT_TO_M:
        raise ValueError(f"unit must be one of {sorted(UNIT_TO_M)}, got {unit!r}")
    return UNIT_TO_M[unit]


def _validate(path: Path, v: np.ndarray, f: np.ndarray) -> None:
    if len(v) == 0:
        raise MeshLoadError(path, "the file has no vertices (empty mesh)")
    if len(f) == 0:
        raise MeshLoadError(path, f"the file has {len(v)} vertices but no triangles (a point cloud or lines?)")
    if not np.isfinite(v).all():
        n = int((~np.isfinite(v).all(axis=1)).sum())
        raise MeshLoadError(path, f"{n} of {len(v)} vertices have NaN or infinite coordinates")
    if f.min() < 0 or f.max() >= len(v):
        raise MeshLoadError(path, f"face indices out of range [0, {len(v)})")
    if not triangle_areas(v, f).sum() > 0:
        raise MeshLoadError(path, "no triangle has a positive area (all faces are degenerate)")


def _rgb_uint8(c) -> np.ndarray:
    """(..., 3|4) colours (uint8 or float in [0, 1]) -> (..., 3) uint8."""
    a = np.asarray(c)
    if np.issubdtype(a.dtype, np.floating):
        a = np.rint(np.clip(a, 0.0, 1.0) * 255.0) if a.size and a.max() <= 1.0 else np.rint(np.clip(a, 0, 255))
    return np.asarray(a[..., :3], np.float64).clip(0, 255).astype(np.uint8)


def _image_rgb(img) -> np.ndarray:
    """A PIL image (any mode) -> (H, W, 3) uint8."""
    return np.asarray(img.convert("RGB"), np.uint8)


def _bake(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(V, 3) uint8 colours of the texture at the vertices' uv (the lookup sample_surface does)."""
    return np.rint(_texture_lookup(texture, np.asarray(uv, np.float64)) * 255.0).astype(np.uint8)


def _weld(mesh: Mesh) -> tuple[Mesh, int]:
    attrs = {k: a for k, a in (("colors", mesh.colors), ("uv", mesh.uv)) if a is not None}
    v, f, out, _ = weld_vertices(mesh.vertices, mesh.faces, attrs)
    welded = replace(mesh, vertices=v, faces=f, normals=None, colors=out.get("colors"), uv=out.get("uv"))
    return welded, len(mesh.vertices) - len(v)


def _uniform(n: int, color) -> np.ndarray:
    return np.tile(np.asarray(color, np.uint8).reshape(1, 3), (n, 1))


# ----------------------------------------------------------------------------- PLY (numpy)
def _read_ply(path: Path, default_color, notes: list[str]):
    try:
        mesh = read_ply(path)
    except (OSError, ValueError) as e:
        reason = str(e).replace(f"malformed PLY file {path}: ", "malformed PLY: ")
        raise MeshLoadError(path, reason) from None
    _validate(path, mesh.vertices, mesh.faces)
    texture = None
    if mesh.texture_file is not None and mesh.uv is not None:
        texture = _load_texture(Path(mesh.texture_file), notes, f"the PLY's TextureFile comment in {path.name}")
    elif mesh.texture_file is not None:
        notes.append(f"{path.name} names a texture ({Path(mesh.texture_file).name}) but has no per-vertex uv: ignored")
    if texture is None:
        mesh = replace(mesh, texture_file=None)
        if mesh.colors is not None:
            source = "vertex"
        else:
            source = "uniform"
            mesh = replace(mesh, colors=_uniform(len(mesh.vertices), default_color))
    else:
        source = "texture"
        if mesh.colors is None and mesh.uv is not None:
            mesh = replace(mesh, colors=_bake(texture, mesh.uv))
    return replace(mesh, normals=None), source, texture


def _load_texture(path: Path, notes: list[str], where: str) -> np.ndarray | None:
    from PIL import Image, UnidentifiedImageError

    if not path.is_file():
        notes.append(f"texture {path} (from {where}) is missing: using a uniform colour instead")
        return None
    try:
        with Image.open(path) as img:
            return _image_rgb(img)
    except (OSError, UnidentifiedImageError, ValueError) as e:
        notes.append(f"texture {path} (from {where}) is unreadable ({e}): using a uniform colour instead")
        return None


# ----------------------------------------------------------------------------- trimesh formats
def _trimesh(fmt: str):
    try:
        import trimesh
    except ImportError:
        raise ImportError(_TRIMESH_HINT.format(fmt=fmt)) from None
    return trimesh


def _has_trimesh() -> bool:
    try:
        return importlib.util.find_spec("trimesh") is not None
    except (ImportError, ValueError):
        return False


def _mtl_textures(obj_path: Path, notes: list[str]) -> dict[str, Path]:
    """material name -> the texture file its ``map_Kd`` names (resolved), for every MTL the OBJ
    references; notes missing MTL files and textures."""
    out: dict[str, Path] = {}
    try:
        text = obj_path.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return out
    for line in text.splitlines():
        words = line.split("#", 1)[0].split(None, 1)
        if len(words) != 2 or words[0] != "mtllib":
            continue
        mtl = obj_path.parent / words[1].strip()
        if not mtl.is_file():
            notes.append(f"material library {mtl.name} (from {obj_path.name}) is missing: materials ignored")
            continue
        current = None
        for raw in mtl.read_text(encoding="utf-8", errors="replace").splitlines():
            w = raw.split("#", 1)[0].split()
            if not w:
                continue
            if w[0] == "newmtl" and len(w) >= 2:
                current = " ".join(w[1:])
            elif w[0].lower() == "map_kd" and len(w) >= 2 and current is not None:
                tex = mtl.parent / w[-1]  # options (-s, -o, ...) come before the file name
                out[current] = tex.resolve()
                if not tex.is_file():
                    notes.append(
                        f"texture {tex.name} of material {current!r} ({mtl.name}) is missing: "
                        "using the material's colour instead"
                    )
    return out


def _gltf_missing_images(path: Path, notes: list[str]) -> None:
    if path.suffix.lower() != ".gltf":
        return
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return  # trimesh says what is wrong with the file
    for img in doc.get("images", []) if isinstance(doc, dict) else []:
        uri = img.get("uri") if isinstance(img, dict) else None
        if isinstance(uri, str) and not uri.startswith("data:") and not (path.parent / uri).is_file():
            notes.append(f"texture {uri} (from {path.name}) is missing: using the material's colour instead")


@dataclass
class _Part:
    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    source: str
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    texture_key: Any = None  # identifies the image (so parts sharing one keep it)
    texture_file: Path | None = None
    extra: dict = field(default_factory=dict)


def _part(trimesh, g, T: np.ndarray, default_color, mtl_textures: dict[str, Path]) -> _Part:
    v = np.asarray(g.vertices, np.float64)
    if not np.allclose(T, np.eye(4)):
        v = v @ T[:3, :3].T + T[:3, 3]
    f = np.asarray(g.faces, np.int64).reshape(-1, 3)
    n = len(v)
    vis = g.visual
    if isinstance(vis, trimesh.visual.TextureVisuals):
        mat = vis.material
        uv = None if vis.uv is None or len(vis.uv) != n else np.asarray(vis.uv, np.float64)
        image, factor, tex_file = None, None, None
        if isinstance(mat, trimesh.visual.material.PBRMaterial):
            image = mat.baseColorTexture
            factor = None if mat.baseColorFactor is None else _rgb_uint8(mat.baseColorFactor)
        elif mat is not None:
            image = getattr(mat, "image", None)
            factor = None if getattr(mat, "diffuse", None) is None else _rgb_uint8(mat.diffuse)
            tex_file = mtl_textures.get(getattr(mat, "name", None) or "")
        if image is not None and uv is not None:
            tex = _image_rgb(image)
            if isinstance(mat, trimesh.visual.material.PBRMaterial) and factor is not None and (factor != 255).any():
                tex = np.rint(tex * (factor / 255.0)).astype(np.uint8)  # glTF: base colour = texture x factor
                tex_file = None
            if tex_file is not None and not Path(tex_file).is_file():
                tex_file = None
            return _Part(v, f, _bake(tex, uv), "texture", uv, tex, id(image), tex_file)
        if factor is not None:
            return _Part(v, f, _uniform(n, factor), "material")
        return _Part(v, f, _uniform(n, default_color), "uniform")
    kind = getattr(vis, "kind", None)
    if kind == "vertex":
        return _Part(v, f, _rgb_uint8(vis.vertex_colors), "vertex")
    if kind == "face":  # one colour per face: a vertex per corner, welded afterwards
        fc = _rgb_uint8(vis.face_colors)
        return _Part(v[f].reshape(-1, 3), np.arange(3 * len(f)).reshape(-1, 3), np.repeat(fc, 3, axis=0), "vertex")
    return _Part(v, f, _uniform(n, default_color), "uniform")


def _read_obj_numpy(path: Path, default_color, notes: list[str]):
    """An OBJ without trimesh: geometry and ``v x y z r g b`` colours (dclpose.core.obj); no MTL."""
    try:
        mesh = read_obj(path)
    except (OSError, ValueError) as e:
        raise MeshLoadError(path, str(e).replace(f"malformed OBJ file {path}: ", "malformed OBJ: ")) from None
    _validate(path, mesh.vertices, mesh.faces)
    if "mtllib" in path.read_text(encoding="utf-8", errors="replace"):
        notes.append(f"{path.name}: materials and textures need trimesh (the `train` extra): ignored")
    if mesh.colors is not None:
        return mesh, "vertex", None
    return replace(mesh, colors=_uniform(len(mesh.vertices), default_color)), "uniform", None


def _read_trimesh(path: Path, fmt: str, default_color, texture_dir, notes: list[str]):
    if fmt == "obj" and not _has_trimesh():
        return _read_obj_numpy(path, default_color, notes)
    trimesh = _trimesh(fmt)
    mtl_textures = _mtl_textures(path, notes) if fmt == "obj" else {}
    if fmt == "gltf":
        _gltf_missing_images(path, notes)
    try:
        scene = trimesh.load(str(path), process=False, force="scene")
    except Exception as e:  # trimesh raises many kinds for a malformed file
        raise MeshLoadError(path, f"unreadable {fmt.upper()} file ({type(e).__name__}: {e})") from None
    parts, skipped = [], []
    for node in scene.graph.nodes_geometry:
        T, name = scene.graph[node]
        g = scene.geometry.get(name)
        if isinstance(g, trimesh.Trimesh) and len(g.faces):
            parts.append(_part(trimesh, g, np.asarray(T, np.float64), default_color, mtl_textures))
        elif g is not None:
            skipped.append(type(g).__name__)
    if not parts:
        what = f" (it holds {', '.join(sorted(set(skipped)))})" if skipped else ""
        raise MeshLoadError(path, f"the file has no triangles{what}")
    if skipped:
        notes.append(
            f"{len(skipped)} parts of {path.name} without triangles ignored ({', '.join(sorted(set(skipped)))})"
        )
    return _merge(path, parts, texture_dir, notes)


def _merge(path: Path, parts: list[_Part], texture_dir, notes: list[str]):
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts])
    v = np.concatenate([p.vertices for p in parts])
    f = np.concatenate([p.faces + o for p, o in zip(parts, offsets)])
    colors = np.concatenate([p.colors for p in parts])
    _validate(path, v, f)
    sources = {p.source for p in parts}
    keys = {p.texture_key for p in parts}
    uv = texture = texture_file = None
    if sources == {"texture"} and len(keys) == 1:  # one image for the whole mesh: keep it
        uv = np.concatenate([p.uv for p in parts if p.uv is not None])
        texture = parts[0].texture
        texture_file = parts[0].texture_file
        if texture_file is None and texture_dir is not None and texture is not None:
            texture_file = Path(texture_dir) / f"{path.stem}_texture.png"
            from PIL import Image

            Path(texture_dir).mkdir(parents=True, exist_ok=True)
            Image.fromarray(texture).save(texture_file)
        source = "texture" if texture_file is not None else "texture-baked"
    elif "texture" in sources:
        n_tex = len({p.texture_key for p in parts if p.source == "texture"})
        notes.append(
            f"{path.name} has {n_tex} textures (or textured and untextured parts): the project's mesh holds one, "
            "so the textures were sampled at the vertices into vertex colours"
        )
        source = "texture-baked" if sources == {"texture"} else "mixed"
    else:
        source = sources.pop() if len(sources) == 1 else "mixed"
    mesh = Mesh(v, f, None, colors, uv, None if texture_file is None else str(Path(texture_file).resolve()))
    return mesh, source, texture


# ----------------------------------------------------------------------------- public API
def read_mesh(
    path,
    unit: Unit,
    *,
    default_color: tuple[int, int, int] = DEFAULT_COLOR,
    texture_dir=None,
    weld: bool = True,
) -> LoadedMesh:
    """Reads a PLY, OBJ, STL, glTF or GLB file into metres (see the module doc for the colours).

    Args:
        path: the mesh file; the format is taken from its suffix.
        unit: the unit of the file's coordinates, ``"mm"`` or ``"m"``.
        default_color: the RGB (0..255) of a mesh whose file has no colour.
        texture_dir: where to write a texture that is not a file of its own (inside a GLB, or a
            glTF's base colour times a factor), so ``mesh.texture_file`` can name it; None: such a
            texture is baked into vertex colours (``LoadedMesh.texture`` still holds the image).
        weld: merge vertices equal in position, colour and uv (an STL is a triangle soup).

    Raises:
        MeshLoadError: the file is missing, unreadable, unsupported, empty, has no triangles, NaN
            vertices or face indices out of range.
        ImportError: a non-PLY file and trimesh is not installed (the ``train`` extra).
    """
    path = Path(path)
    scale = _unit_scale(unit)
    if not path.is_file():
        raise MeshLoadError(path, "no such file")
    fmt = path.suffix.lower().lstrip(".")
    if f".{fmt}" not in SUPPORTED_SUFFIXES:
        raise MeshLoadError(path, f"unsupported format {path.suffix!r} (supported: {', '.join(SUPPORTED_SUFFIXES)})")
    notes: list[str] = []
    if fmt == "ply":
        mesh, source, texture = _read_ply(path, default_color, notes)
    else:
        mesh, source, texture = _read_trimesh(path, fmt, default_color, texture_dir, notes)
    n_welded = 0
    if weld:
        mesh, n_welded = _weld(mesh)
    mesh = replace(mesh, vertices=mesh.vertices * scale)
    return LoadedMesh(mesh, path, fmt, unit, source, texture, tuple(notes), n_welded)


def load_mesh(path, unit: Unit, **kwargs) -> Mesh:
    """The mesh of :func:`read_mesh` (metres); its notes are issued as :class:`MeshFormatWarning`."""
    loaded = read_mesh(path, unit, **kwargs)
    for note in loaded.warnings:
        warnings.warn(note, MeshFormatWarning, stacklevel=2)
    return loaded.mesh


def check_size(mesh_m: Mesh, unit: str, plausible_size_m: tuple[float, float] = PLAUSIBLE_SIZE_M) -> float:
    """Returns the bounding-box diagonal (metres); :class:`MeshSizeError` if it is outside
    ``plausible_size_m``, with the unit that would fit (e.g. a mesh declared in metres that is
    150 units across is 150 mm, not 150 m)."""
    scale = _unit_scale(unit)
    _, size = bbox_extents(mesh_m.vertices)
    diag = float(np.linalg.norm(size))
    lo, hi = plausible_size_m
    if lo <= diag <= hi:
        return diag
    units_across = diag / scale
    hint = ""
    for other, s in UNIT_TO_M.items():
        if other != unit and lo <= units_across * s <= hi:
            hint = f": is it in {'millimetres' if other == 'mm' else 'metres'}? (then pass unit={other!r})"
    raise MeshSizeError(
        f"the mesh is {units_across:.6g} {unit} across (bounding-box diagonal {diag:.6g} m), outside the plausible "
        f"{lo * MM_PER_M:g} mm - {hi:g} m for an object{hint}"
    )


def normalize_mesh(
    mesh_m: Mesh,
    unit: str,
    *,
    plausible_size_m: tuple[float, float] = PLAUSIBLE_SIZE_M,
    weld: bool = True,
) -> tuple[Mesh, Normalization]:
    """Centres a mesh (metres) on its bounding-box centre (the BOP convention), welds duplicate
    vertices and checks its size against ``unit`` (the unit its file was declared in).

    Returns ``(mesh, Normalization)``; ``Normalization.offset_m`` was added to every vertex (so a
    pose of the original mesh is ``t_orig = t + R @ offset``). Raises :class:`MeshSizeError`.
    """
    diag = check_size(mesh_m, unit, plausible_size_m)
    n_welded = 0
    if weld:
        mesh_m, n_welded = _weld(mesh_m)
    lo, size = bbox_extents(mesh_m.vertices)
    offset = -(lo + size / 2.0)
    mesh_m = replace(mesh_m, vertices=mesh_m.vertices + offset)
    return mesh_m, Normalization(offset, size, diag, n_welded)
