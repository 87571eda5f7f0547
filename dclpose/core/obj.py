"""A small Wavefront OBJ reader: vertices (with the common ``v x y z r g b`` colour extension)
and faces; polygons are triangulated as fans. Units are whatever the file holds.

Per-vertex texture coordinates, normals, materials and groups are ignored: an OBJ's ``vt`` / ``vn``
are indexed per face corner, not per vertex, and onboarding needs only the geometry and colours.
Numpy only.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dclpose.core.ply import Mesh

__all__ = ["parse_obj", "read_obj"]


def _index(token: str, n_vertices: int, line_no: int) -> int:
    head = token.split("/", 1)[0]
    try:
        i = int(head)
    except ValueError:
        raise ValueError(f"line {line_no}: bad face index {token!r}") from None
    if i == 0:
        raise ValueError(f"line {line_no}: OBJ indices start at 1, got 0")
    i = i - 1 if i > 0 else n_vertices + i  # negative indices count back from the last vertex
    if not 0 <= i < n_vertices:
        raise ValueError(f"line {line_no}: face index {token!r} out of range (have {n_vertices} vertices)")
    return i


def parse_obj(text: str) -> Mesh:
    """Returns the Mesh of OBJ text; raises ValueError naming the line of a malformed entry."""
    vertices: list[list[float]] = []
    colors: list[list[float]] = []
    faces: list[tuple[int, int, int]] = []
    for line_no, raw in enumerate(text.splitlines(), 1):
        words = raw.split("#", 1)[0].split()
        if not words:
            continue
        key = words[0]
        if key == "v":
            try:
                nums = [float(w) for w in words[1:]]
            except ValueError:
                raise ValueError(f"line {line_no}: bad vertex {raw.strip()!r}") from None
            if len(nums) not in (3, 4, 6, 7):
                raise ValueError(f"line {line_no}: a vertex needs 3 coordinates, got {len(nums)} numbers")
            vertices.append(nums[:3])
            if len(nums) >= 6:
                colors.append(nums[3:6] if len(nums) == 6 else nums[4:7])
        elif key == "f":
            if len(words) < 4:
                raise ValueError(f"line {line_no}: a face needs at least 3 vertices")
            idx = [_index(w, len(vertices), line_no) for w in words[1:]]
            faces += [(idx[0], idx[k], idx[k + 1]) for k in range(1, len(idx) - 1)]
    if not vertices:
        raise ValueError("no vertices ('v' lines)")
    v = np.asarray(vertices, np.float64)
    if not np.isfinite(v).all():
        raise ValueError("vertices have NaN or infinite coordinates")
    rgb = None
    if colors:
        if len(colors) != len(vertices):
            raise ValueError(f"{len(colors)} of {len(vertices)} vertices have colours; all or none must")
        c = np.asarray(colors, np.float64)
        c = c * 255.0 if c.size and c.max() <= 1.0 else c
        rgb = np.clip(np.rint(c), 0, 255).astype(np.uint8)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    return Mesh(vertices=v, faces=f, colors=rgb)


def read_obj(path) -> Mesh:
    """Reads an OBJ file. Raises ``ValueError`` naming ``path`` for malformed files."""
    path = Path(path)
    text = path.read_text(encoding="utf-8", errors="replace")
    try:
        return parse_obj(text)
    except ValueError as e:
        raise ValueError(f"malformed OBJ file {path}: {e}") from None
