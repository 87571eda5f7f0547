"""PLY mesh reading and writing (numpy only).

``read_ply`` understands ``ascii``, ``binary_little_endian`` and ``binary_big_endian`` files with
any property order and any of the PLY scalar types (``char`` ... ``double`` and the ``int8`` ...
``float64`` spellings), list properties with any count/index types, and elements it does not know
(they are parsed and skipped). Polygons are triangulated as fans (v0, vk, vk+1).

Units are whatever the file holds: BOP models are millimetres; ``dclpose.core.bop.models.load_model``
converts to metres.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

__all__ = ["Mesh", "read_ply", "write_ply"]

_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
    "int64": "i8",
    "uint64": "u8",
}
_STRUCT = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I", "f4": "f", "f8": "d", "i8": "q", "u8": "Q"}
_UV_NAMES = [("texture_u", "texture_v"), ("s", "t"), ("u", "v"), ("texture_s", "texture_t")]
_RGB_NAMES = [("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue")]


@dataclass
class Mesh:
    """A triangle mesh. ``vertices`` are in the file's units (BOP: mm) unless stated otherwise."""

    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64
    normals: np.ndarray | None = None  # (V, 3) float64
    colors: np.ndarray | None = None  # (V, 3) uint8 RGB
    uv: np.ndarray | None = None  # (V, 2) float64 (u, v), v pointing up (OBJ/PLY)
    texture_file: str | None = None  # absolute path of the texture image

    def scaled(self, factor: float) -> Mesh:
        """A copy with vertices multiplied by ``factor`` (e.g. 1e-3 for mm -> m)."""
        return replace(self, vertices=self.vertices * factor)


@dataclass
class _Prop:
    name: str
    dtype: str  # numpy code without byte order, e.g. "f4"
    count_dtype: str | None  # set for list properties


@dataclass
class _Element:
    name: str
    count: int
    props: list


class _Fmt(ValueError):
    pass


MAX_ELEMENT_COUNT = 2**31 - 1  # records of one element
MAX_LIST_LENGTH = 1 << 16  # entries of one list property in one record (e.g. a polygon's vertices)


def _list_length(c, el: _Element) -> int:
    """Returns a list property's length read from the file; _Fmt unless a non-negative integer
    within MAX_LIST_LENGTH (an ascii file may hold 'inf', '-1' or '2.5' there)."""
    c = float(c)
    if not (np.isfinite(c) and c == int(c) and 0 <= c <= MAX_LIST_LENGTH):
        raise _Fmt(f"bad list length {c:g} in element '{el.name}' (must be an integer in 0..{MAX_LIST_LENGTH})")
    return int(c)


# ----------------------------------------------------------------------------- header
def _parse_header(data: bytes):
    if not data.startswith(b"ply"):
        raise _Fmt("missing 'ply' magic")
    pos, fmt, elements, comments = 0, None, [], []
    while True:
        nl = data.find(b"\n", pos)
        if nl < 0 or pos > 1 << 20:
            raise _Fmt("no 'end_header' line")
        line = data[pos:nl].decode("ascii", errors="replace").strip()
        pos = nl + 1
        words = line.split()
        if not words or words[0] in ("ply", "obj_info"):
            continue
        key = words[0]
        if key == "end_header":
            break
        if key == "comment":
            comments.append(line[len("comment") :].strip())
        elif key == "format":
            if len(words) < 2 or words[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise _Fmt(f"unknown format line {line!r}")
            fmt = words[1]
        elif key == "element":
            if len(words) != 3 or not (words[2].isascii() and words[2].isdigit()) or int(words[2]) > MAX_ELEMENT_COUNT:
                raise _Fmt(f"bad element line {line!r} (the count must be an integer in 0..{MAX_ELEMENT_COUNT})")
            elements.append(_Element(words[1], int(words[2]), []))
        elif key == "property":
            if not elements:
                raise _Fmt(f"property before any element: {line!r}")
            if len(words) == 5 and words[1] == "list":
                if words[2] not in _TYPES or words[3] not in _TYPES:
                    raise _Fmt(f"unknown type in {line!r}")
                elements[-1].props.append(_Prop(words[4], _TYPES[words[3]], _TYPES[words[2]]))
            elif len(words) == 3 and words[1] in _TYPES:
                elements[-1].props.append(_Prop(words[2], _TYPES[words[1]], None))
            else:
                raise _Fmt(f"bad property line {line!r}")
        else:
            raise _Fmt(f"unknown header line {line!r}")
    if fmt is None:
        raise _Fmt("no 'format' line")
    return fmt, elements, comments, pos


# ----------------------------------------------------------------------------- binary body
def _read_binary(data: bytes, pos: int, el: _Element, bo: str):
    """Returns ({name: array (n,) or (counts, flat)}, new pos)."""
    n = el.count
    lists = any(p.count_dtype for p in el.props)
    if not lists:
        dt = np.dtype([(f"p{i}", bo + p.dtype) for i, p in enumerate(el.props)])
        if pos + n * dt.itemsize > len(data):
            raise _Fmt(f"file truncated in element '{el.name}'")
        arr = np.frombuffer(data, dt, count=n, offset=pos)
        cols = {p.name: arr[f"p{i}"] for i, p in enumerate(el.props)}
        return cols, pos + n * dt.itemsize
    if n == 0:
        return {
            p.name: ((np.zeros(0, np.int64), np.zeros(0, p.dtype)) if p.count_dtype else np.zeros(0, p.dtype))
            for p in el.props
        }, pos
    fast = _read_binary_constant_lists(data, pos, el, bo)
    return fast if fast is not None else _read_binary_slow(data, pos, el, bo)


def _read_binary_constant_lists(data, pos, el, bo):
    """Fast path: every record's lists have the same lengths as the first record's."""
    fields, off = [], pos
    for i, p in enumerate(el.props):
        if p.count_dtype:
            cdt = np.dtype(bo + p.count_dtype)
            if off + cdt.itemsize > len(data):
                raise _Fmt(f"file truncated in element '{el.name}'")
            c = _list_length(np.frombuffer(data, cdt, count=1, offset=off)[0], el)
            fields += [(f"c{i}", cdt), (f"p{i}", bo + p.dtype, (c,))]
            off += cdt.itemsize + c * np.dtype(p.dtype).itemsize
        else:
            fields.append((f"p{i}", bo + p.dtype))
            off += np.dtype(p.dtype).itemsize
    dt = np.dtype(fields)
    if pos + el.count * dt.itemsize > len(data):
        return None
    arr = np.frombuffer(data, dt, count=el.count, offset=pos)
    cols = {}
    for i, p in enumerate(el.props):
        if p.count_dtype:
            counts = arr[f"c{i}"].astype(np.int64)
            if np.any(counts != counts[0]):
                return None
            vals = arr[f"p{i}"].reshape(el.count, -1)
            cols[p.name] = (counts, vals.reshape(-1))
        else:
            cols[p.name] = arr[f"p{i}"]
    return cols, pos + el.count * dt.itemsize


def _read_binary_slow(data, pos, el, bo):
    vals = {p.name: [] for p in el.props}
    counts = {p.name: [] for p in el.props if p.count_dtype}
    try:
        for _ in range(el.count):
            for p in el.props:
                if p.count_dtype:
                    fc = bo + _STRUCT[p.count_dtype]
                    (c,) = struct.unpack_from(fc, data, pos)
                    c = _list_length(c, el)
                    pos += struct.calcsize(fc)
                    fv = f"{bo}{c}{_STRUCT[p.dtype]}"
                    vals[p.name].extend(struct.unpack_from(fv, data, pos))
                    counts[p.name].append(c)
                    pos += struct.calcsize(fv)
                else:
                    fv = bo + _STRUCT[p.dtype]
                    vals[p.name].append(struct.unpack_from(fv, data, pos)[0])
                    pos += struct.calcsize(fv)
    except struct.error:
        raise _Fmt(f"file truncated in element '{el.name}'") from None
    cols = {}
    for p in el.props:
        v = np.asarray(vals[p.name], dtype=p.dtype)
        cols[p.name] = (np.asarray(counts[p.name], np.int64), v) if p.count_dtype else v
    return cols, pos


# ----------------------------------------------------------------------------- ascii body
def _read_ascii(values: np.ndarray, cur: int, el: _Element):
    n, props = el.count, el.props
    if not any(p.count_dtype for p in props):
        k = len(props)
        if cur + n * k > len(values):
            raise _Fmt(f"file truncated in element '{el.name}'")
        block = values[cur : cur + n * k].reshape(n, k)
        return {p.name: block[:, i].astype(p.dtype) for i, p in enumerate(props)}, cur + n * k
    if n == 0:
        return {
            p.name: ((np.zeros(0, np.int64), np.zeros(0, p.dtype)) if p.count_dtype else np.zeros(0, p.dtype))
            for p in props
        }, cur
    # Fast path: the list lengths of the first record hold for all records.
    layout: list[tuple[int, int | None]] = []
    off = cur
    for p in props:
        if p.count_dtype:
            if off >= len(values):
                raise _Fmt(f"file truncated in element '{el.name}'")
            c = _list_length(values[off], el)
            layout.append((off - cur, c))
            off += 1 + c
        else:
            layout.append((off - cur, None))
            off += 1
    rec = off - cur
    if cur + n * rec <= len(values):
        block = values[cur : cur + n * rec].reshape(n, rec)
        if all(c is None or np.all(block[:, o] == c) for o, c in layout):
            cols: dict[str, np.ndarray | tuple[np.ndarray, np.ndarray]] = {}
            for p, (o, length) in zip(props, layout):
                if length is None:
                    cols[p.name] = block[:, o].astype(p.dtype)
                else:
                    cols[p.name] = (
                        np.full(n, length, np.int64),
                        block[:, o + 1 : o + 1 + length].reshape(-1).astype(p.dtype),
                    )
            return cols, cur + n * rec
    vals: dict[str, list[np.ndarray]] = {p.name: [] for p in props}
    counts: dict[str, list[int]] = {p.name: [] for p in props if p.count_dtype}
    for _ in range(n):
        for p in props:
            if cur >= len(values):
                raise _Fmt(f"file truncated in element '{el.name}'")
            if p.count_dtype:
                c = _list_length(values[cur], el)
                if cur + 1 + c > len(values):
                    raise _Fmt(f"file truncated in element '{el.name}'")
                vals[p.name].append(values[cur + 1 : cur + 1 + c])
                counts[p.name].append(c)
                cur += 1 + c
            else:
                vals[p.name].append(values[cur])
                cur += 1
    cols = {}
    for p in props:
        if p.count_dtype:
            flat = np.concatenate(vals[p.name]) if vals[p.name] else np.zeros(0)
            cols[p.name] = (np.asarray(counts[p.name], np.int64), flat.astype(p.dtype))
        else:
            cols[p.name] = np.asarray(vals[p.name]).astype(p.dtype)
    return cols, cur


# ----------------------------------------------------------------------------- assembly
def _triangulate(counts: np.ndarray, flat: np.ndarray) -> np.ndarray:
    flat = flat.astype(np.int64)
    if len(counts) == 0:
        return np.zeros((0, 3), np.int64)
    if np.all(counts == 3):
        return flat.reshape(-1, 3)
    if np.any(counts < 3):
        raise _Fmt("a face has fewer than 3 vertices")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    n_tri = counts - 2
    face_of_tri = np.repeat(np.arange(len(counts)), n_tri)
    k = np.arange(n_tri.sum()) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri) + 1
    s = starts[face_of_tri]
    return np.stack([flat[s], flat[s + k], flat[s + k + 1]], axis=1)


def _pick(cols: dict, options):
    for names in options:
        if all(nm in cols for nm in names):
            return names
    return None


def read_ply(path) -> Mesh:
    """Reads a PLY mesh. Raises ``ValueError`` naming ``path`` for malformed files."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise FileNotFoundError(f"PLY file not found: {path}") from None
    try:
        return _decode(data, path)
    except ValueError as e:  # _Fmt and numeric conversion errors
        raise ValueError(f"malformed PLY file {path}: {e}") from None


def _decode(data: bytes, path: Path) -> Mesh:
    fmt, elements, comments, pos = _parse_header(data)
    parsed = {}
    if fmt == "ascii":
        text = data[pos:].decode("ascii", errors="strict")
        values = np.asarray(text.split(), dtype=np.float64)
        cur = 0
        for el in elements:
            parsed[el.name], cur = _read_ascii(values, cur, el)
    else:
        bo = "<" if fmt == "binary_little_endian" else ">"
        for el in elements:
            parsed[el.name], pos = _read_binary(data, pos, el, bo)

    vcols = parsed.get("vertex")
    if vcols is None or not all(k in vcols for k in "xyz"):
        raise _Fmt("no 'vertex' element with x, y, z")
    vertices = np.stack([vcols[k] for k in "xyz"], axis=1).astype(np.float64)
    n_v = len(vertices)
    normals = colors = uv = None
    if all(k in vcols for k in ("nx", "ny", "nz")):
        normals = np.stack([vcols[k] for k in ("nx", "ny", "nz")], axis=1).astype(np.float64)
    rgb = _pick(vcols, _RGB_NAMES)
    if rgb is not None:
        c = np.stack([vcols[k] for k in rgb], axis=1)
        if np.issubdtype(c.dtype, np.floating):
            c = c * 255.0 if c.size and c.max() <= 1.0 else c
            c = np.rint(c)
        colors = np.clip(c, 0, 255).astype(np.uint8)
    uvn = _pick(vcols, _UV_NAMES)
    if uvn is not None:
        uv = np.stack([vcols[k] for k in uvn], axis=1).astype(np.float64)

    faces = np.zeros((0, 3), np.int64)
    fcols = parsed.get("face")
    if fcols is not None:
        key = next((k for k in ("vertex_indices", "vertex_index") if k in fcols), None)
        if key is None or not isinstance(fcols[key], tuple):
            raise _Fmt("'face' element has no 'vertex_indices' list property")
        faces = _triangulate(*fcols[key])
    if faces.size and (faces.min() < 0 or faces.max() >= n_v):
        raise _Fmt(f"face index out of range [0, {n_v})")

    texture_file = None
    for c in comments:
        words = c.split(None, 1)
        if len(words) == 2 and words[0] == "TextureFile":
            texture_file = str((path.parent / words[1].strip()).resolve())
    return Mesh(vertices, faces, normals, colors, uv, texture_file)


# ----------------------------------------------------------------------------- writing
def write_ply(
    path,
    vertices,
    faces,
    normals=None,
    colors=None,
    uv=None,
    texture_file=None,
    binary: bool = True,
    float_type: str = "float",
) -> None:
    """Writes a triangle mesh. ``float_type`` is "float" (BOP's choice) or "double".

    ``texture_file`` is written as ``comment TextureFile <name>``; an absolute path is stored
    relative to the PLY's directory.
    """
    path = Path(path)
    if float_type not in ("float", "double"):
        raise ValueError(f"float_type must be 'float' or 'double', got {float_type!r}")
    fcode = _TYPES[float_type]
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"face index out of range [0, {len(v)}) for {path}")
    cols = [("x", fcode, v[:, 0]), ("y", fcode, v[:, 1]), ("z", fcode, v[:, 2])]
    for names, arr, code, width in (
        (("nx", "ny", "nz"), normals, fcode, 3),
        (("red", "green", "blue"), colors, "u1", 3),
        (("texture_u", "texture_v"), uv, fcode, 2),
    ):
        if arr is not None:
            arr = np.asarray(arr)
            if arr.shape != (len(v), width):
                raise ValueError(f"{names} must have shape ({len(v)}, {width}), got {arr.shape}")
            cols += [(nm, code, arr[:, i]) for i, nm in enumerate(names)]
    inv = {"f4": "float", "f8": "double", "u1": "uchar"}
    head = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0"]
    if texture_file is not None:
        tf = str(texture_file)
        if os.path.isabs(tf):
            tf = os.path.relpath(tf, path.parent.resolve())
        head.append(f"comment TextureFile {tf}")
    head.append(f"element vertex {len(v)}")
    head += [f"property {inv[code]} {nm}" for nm, code, _ in cols]
    head += [f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    header = ("\n".join(head) + "\n").encode("ascii")

    if binary:
        vrec = np.empty(len(v), np.dtype([(nm, "<" + code) for nm, code, _ in cols]))
        for nm, _, a in cols:
            vrec[nm] = a
        frec = np.empty(len(f), np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
        frec["n"] = 3
        frec["i"] = f
        body = vrec.tobytes() + frec.tobytes()
    else:
        ffmt = "%.9g" if float_type == "float" else "%.17g"
        row_fmt = " ".join("%d" if code == "u1" else ffmt for _, code, _ in cols)
        table = np.stack([a.astype(np.float64) for _, _, a in cols], axis=1)
        lines = [row_fmt % tuple(row) for row in table.tolist()]
        lines += [f"3 {a} {b} {c}" for a, b, c in f.tolist()]
        body = ("\n".join(lines) + "\n").encode("ascii") if lines else b""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(header + body)
    os.replace(tmp, path)
