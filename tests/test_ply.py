"""PLY reader/writer: formats, property orders and types, polygons, colours, uv, unknown elements."""

import struct

import numpy as np
import pytest
from mesh_fixtures import box_mesh_mm

from dclpose.core.ply import read_ply, write_ply


def _cube():
    v, f = box_mesh_mm(0.5, 0.5, 0.5, np.float64)
    return v + 0.25, f  # corners at 0 and 0.5


@pytest.mark.parametrize("binary", [True, False])
def test_round_trip_with_attributes(tmp_path, binary):
    v, f = _cube()
    rng = np.random.default_rng(0)
    n = rng.normal(size=(8, 3)).astype(np.float32)
    c = rng.integers(0, 256, (8, 3)).astype(np.uint8)
    uv = rng.random((8, 2)).astype(np.float32)
    p = tmp_path / "m.ply"
    write_ply(p, v, f, normals=n, colors=c, uv=uv, texture_file="tex.png", binary=binary)
    m = read_ply(p)
    np.testing.assert_array_equal(m.vertices, v)
    np.testing.assert_array_equal(m.faces, f)
    assert m.faces.dtype == np.int64 and m.vertices.dtype == np.float64
    np.testing.assert_array_equal(m.normals, n)
    np.testing.assert_array_equal(m.colors, c)
    assert m.colors.dtype == np.uint8
    np.testing.assert_array_equal(m.uv, uv)
    assert m.texture_file == str((tmp_path / "tex.png").resolve())


def test_double_round_trip_is_exact(tmp_path):
    v = np.random.default_rng(1).normal(size=(50, 3))
    f = np.array([[0, 1, 2], [3, 4, 5]])
    for binary in (True, False):
        write_ply(tmp_path / "d.ply", v, f, binary=binary, float_type="double")
        np.testing.assert_array_equal(read_ply(tmp_path / "d.ply").vertices, v)


def test_ascii_polygons_fan_triangulated_and_unknown_elements(tmp_path):
    text = """ply
format ascii 1.0
comment made by hand
obj_info nothing
element vertex 6
property float z
property uchar red
property float x
property double y
property uchar green
property uchar blue
property short extra
element material 2
property list uchar float weights
property int id
element face 3
property list int uint vertex_index
property uchar flag
end_header
0 10 0 0 20 30 -1
0 11 1 0 21 31 -2
0 12 1 1 22 32 -3
0 13 0 1 23 33 -4
1 14 0.5 0.5 24 34 -5
2 15 2 2 25 35 -6
3 0.1 0.2 0.3 7
1 9.5 8
4 0 1 2 3 1
3 0 1 4 0
5 0 1 2 3 5 1
"""
    p = tmp_path / "a.ply"
    p.write_text(text)
    m = read_ply(p)
    np.testing.assert_array_equal(m.vertices[:, 0], [0, 1, 1, 0, 0.5, 2])
    np.testing.assert_array_equal(m.vertices[:, 2], [0, 0, 0, 0, 1, 2])
    np.testing.assert_array_equal(m.colors[:, 0], [10, 11, 12, 13, 14, 15])
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3], [0, 1, 4], [0, 1, 2], [0, 2, 3], [0, 3, 5]])
    assert m.normals is None and m.uv is None and m.texture_file is None


def _binary_ply(bo: str, faces, extra_element: bool) -> bytes:
    fmt = {"<": "binary_little_endian", ">": "binary_big_endian"}[bo]
    head = [
        "ply",
        f"format {fmt} 1.0",
        "comment TextureFile sub/t.png",
        "element vertex 5",
        "property double x",
        "property float s",
        "property float y",
        "property float t",
        "property int8 tag",
        "property float64 z",
    ]
    body = b""
    verts = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0.5, 0.5, 1)]
    for i, (x, y, z) in enumerate(verts):
        body += struct.pack(bo + "dfffbd", x, x * 0.5, y, y * 0.25, -i, z)
    if extra_element:
        head += ["element junk 2", "property list uchar int things", "property ushort k"]
        body += struct.pack(bo + "B3iH", 3, 7, 8, 9, 1) + struct.pack(bo + "BH", 0, 2)
    head += [f"element face {len(faces)}", "property list int uint32 vertex_indices"]
    for fc in faces:
        body += struct.pack(bo + "i", len(fc)) + struct.pack(bo + f"{len(fc)}I", *fc)
    return ("\n".join(head + ["end_header"]) + "\n").encode() + body


@pytest.mark.parametrize("bo", ["<", ">"])
def test_binary_mixed_polygons_endianness_unknown_element(tmp_path, bo):
    (tmp_path / "sub").mkdir()
    p = tmp_path / "b.ply"
    p.write_bytes(_binary_ply(bo, [(0, 1, 2, 3), (0, 1, 4), (1, 2, 4)], extra_element=True))
    m = read_ply(p)
    np.testing.assert_array_equal(m.vertices[4], [0.5, 0.5, 1])
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3], [0, 1, 4], [1, 2, 4]])
    np.testing.assert_allclose(m.uv[:, 0], m.vertices[:, 0] * 0.5)  # s/t names
    np.testing.assert_allclose(m.uv[:, 1], m.vertices[:, 1] * 0.25)
    assert m.texture_file == str((tmp_path / "sub" / "t.png").resolve())


def test_binary_constant_quads_fast_path(tmp_path):
    p = tmp_path / "q.ply"
    p.write_bytes(_binary_ply("<", [(0, 1, 2, 3), (3, 2, 1, 0)], extra_element=False))
    np.testing.assert_array_equal(read_ply(p).faces, [[0, 1, 2], [0, 2, 3], [3, 2, 1], [3, 1, 0]])


def test_large_binary_file_loads(tmp_path):
    rng = np.random.default_rng(0)
    v = rng.normal(size=(200_000, 3))
    f = rng.integers(0, len(v), (400_000, 3))
    n = rng.normal(size=v.shape)
    write_ply(tmp_path / "big.ply", v, f, normals=n, colors=rng.integers(0, 256, v.shape))
    m = read_ply(tmp_path / "big.ply")
    assert m.vertices.shape == (200_000, 3) and m.faces.shape == (400_000, 3)
    np.testing.assert_array_equal(m.faces, f)
    np.testing.assert_array_equal(m.vertices, v.astype(np.float32))


def test_point_cloud_without_faces(tmp_path):
    p = tmp_path / "pc.ply"
    p.write_text(
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n1 2 3\n4 5 6\n"
    )
    m = read_ply(p)
    assert m.vertices.shape == (2, 3) and m.faces.shape == (0, 3)


@pytest.mark.parametrize(
    "content",
    [
        b"not a ply\n",
        b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\n",  # no end_header
        b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        b"property float z\nend_header\n" + b"\0" * 20,  # truncated
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n"
        b"element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n3 0 1 2\n",
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n"
        b"end_header\n0 zero 0\n",
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty quux x\nend_header\n0\n",
    ],
)
def test_malformed_files_raise_value_error_with_path(tmp_path, content):
    p = tmp_path / "broken.ply"
    p.write_bytes(content)
    with pytest.raises(ValueError, match="broken.ply"):
        read_ply(p)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_ply(tmp_path / "nope.ply")


def test_float_colours_are_scaled(tmp_path):
    p = tmp_path / "c.ply"
    p.write_text(
        "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
        "property float z\nproperty float red\nproperty float green\nproperty float blue\n"
        "end_header\n0 0 0 1.0 0.5 0\n"
    )
    assert read_ply(p).colors.tolist() == [[255, 128, 0]]
