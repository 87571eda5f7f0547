"""dclpose.objects.mesh_formats reads the same triangles from PLY, OBJ (+ MTL + texture), STL and
glTF / GLB into metres with the colours each format carries; it refuses broken files with the file
and the reason, and normalize_mesh centres, welds and checks the size against the unit."""

import json
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest
from mesh_fixtures import box_mesh_mm
from PIL import Image

from dclpose.core.mesh import sample_surface
from dclpose.core.ply import Mesh, write_ply
from dclpose.objects.mesh_formats import (
    DEFAULT_COLOR,
    MeshFormatWarning,
    MeshLoadError,
    MeshSizeError,
    load_mesh,
    normalize_mesh,
    read_mesh,
)

trimesh = pytest.importorskip("trimesh")  # the `train` extra (PLY alone needs only numpy)

ROOT = Path(__file__).resolve().parents[1]
V_MM, F = box_mesh_mm(40, 30, 20, np.float64)  # 8 vertices, 12 triangles
F = F.astype(np.int64)
COLORS = np.array([[i * 30, 255 - i * 30, (i * 77) % 256] for i in range(8)], np.uint8)
# an 8 x 8 texture of four 4 x 4 quadrants; uv (0.25, 0.75) is the middle of the top-left one (v up)
QUADRANTS = {
    (0.25, 0.75): (255, 0, 0),
    (0.75, 0.75): (0, 255, 0),
    (0.25, 0.25): (0, 0, 255),
    (0.75, 0.25): (255, 255, 0),
}


def texture_image() -> Image.Image:
    img = np.zeros((8, 8, 3), np.uint8)
    for (u, v), rgb in QUADRANTS.items():
        r0, c0 = (0 if v > 0.5 else 4), (0 if u < 0.5 else 4)
        img[r0 : r0 + 4, c0 : c0 + 4] = rgb
    return Image.fromarray(img)


def face_uv() -> np.ndarray:
    """(12, 3, 2) per-corner uv: each side of the box inside one quadrant (sides 0-3: the four, 4-5: red)."""
    centres = list(QUADRANTS)
    out = np.zeros((12, 3, 2))
    for k in range(12):
        cu, cv = centres[min(k // 2, 3)] if k // 2 < 4 else centres[0]
        out[k] = [[cu - 0.1, cv - 0.1], [cu + 0.1, cv - 0.1], [cu, cv + 0.1]]
    return out


def triangles(mesh: Mesh, decimals: int = 9) -> set:
    """The mesh's triangles as sets of rounded corner positions (order and indexing free)."""
    tri = np.round(mesh.vertices[mesh.faces], decimals)
    return {tuple(sorted(map(tuple, t))) for t in tri}


REFERENCE = triangles(Mesh(V_MM / 1000.0, F))


def write_obj(path: Path, with_colors=False, uv=None, mtl=None):
    lines = [f"mtllib {mtl}", "usemtl skin"] if mtl else []
    for i, p in enumerate(V_MM):
        c = " ".join(f"{x / 255:.6f}" for x in COLORS[i]) if with_colors else ""
        lines.append(f"v {p[0]:.9g} {p[1]:.9g} {p[2]:.9g} {c}".rstrip())
    if uv is None:
        lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in F]
    else:
        lines += [f"vt {u:.6f} {v:.6f}" for u, v in uv.reshape(-1, 2)]
        lines += [f"f {a + 1}/{3 * k + 1} {b + 1}/{3 * k + 2} {c + 1}/{3 * k + 3}" for k, (a, b, c) in enumerate(F)]
    path.write_text("\n".join(lines) + "\n")


def soup_with_texture_visual(material) -> "trimesh.Trimesh":
    v = V_MM[F].reshape(-1, 3)
    return trimesh.Trimesh(
        v,
        np.arange(36).reshape(-1, 3),
        process=False,
        visual=trimesh.visual.TextureVisuals(uv=face_uv().reshape(-1, 2), material=material),
    )


# ----------------------------------------------------------------------------- same triangles, every format
def test_the_same_triangles_in_every_format_give_the_same_mesh(tmp_path):
    write_ply(tmp_path / "bin.ply", V_MM, F, colors=COLORS)
    write_ply(tmp_path / "ascii_m.ply", V_MM / 1000.0, F, colors=COLORS, binary=False, float_type="double")
    write_obj(tmp_path / "plain.obj")
    write_obj(tmp_path / "colored.obj", with_colors=True)
    soup = trimesh.Trimesh(V_MM[F].reshape(-1, 3), np.arange(36).reshape(-1, 3), process=False)
    soup.export(tmp_path / "soup.stl")
    red = trimesh.Trimesh(V_MM, F, process=False)
    red.visual = trimesh.visual.TextureVisuals(
        material=trimesh.visual.material.PBRMaterial(baseColorFactor=[200, 10, 30, 255])
    )
    red.export(tmp_path / "red.glb")
    (tmp_path / "red.gltf").write_bytes(red.export(file_type="gltf", embed_buffers=True)["model.gltf"])

    expect = {  # file, unit -> colour source, vertex colours (None: per vertex as COLORS)
        ("bin.ply", "mm"): ("vertex", None),
        ("ascii_m.ply", "m"): ("vertex", None),
        ("plain.obj", "mm"): ("uniform", DEFAULT_COLOR),
        ("colored.obj", "mm"): ("vertex", None),
        ("soup.stl", "mm"): ("uniform", DEFAULT_COLOR),
        ("red.glb", "mm"): ("material", (200, 10, 30)),
        ("red.gltf", "mm"): ("material", (200, 10, 30)),
    }
    for (name, unit), (source, color) in expect.items():
        loaded = read_mesh(tmp_path / name, unit)
        m = loaded.mesh
        assert loaded.color_source == source, name
        assert len(m.vertices) == 8 and len(m.faces) == 12, (name, len(m.vertices))  # welded (the STL soup too)
        assert triangles(m) == REFERENCE, name
        assert m.colors is not None and m.colors.dtype == np.uint8 and m.uv is None and m.texture_file is None
        if color is None:  # the colour of each corner travels with its position
            got = {tuple(np.round(p * 1000, 6)): tuple(c) for p, c in zip(m.vertices, m.colors)}
            want = {tuple(np.round(p, 6)): tuple(c) for p, c in zip(V_MM, COLORS)}
            assert all(np.abs(np.subtract(got[k], want[k])).max() <= 1 for k in want), name
        else:
            assert (m.colors == np.asarray(color, np.uint8)).all(), name
        assert not loaded.warnings, (name, loaded.warnings)
    assert read_mesh(tmp_path / "soup.stl", "mm").n_welded == 36 - 8


def test_obj_with_mtl_and_texture_keeps_uv_and_the_texture_file(tmp_path):
    texture_image().save(tmp_path / "skin.png")
    (tmp_path / "box.mtl").write_text("newmtl skin\nKd 0.8 0.8 0.8\nmap_Kd skin.png\n")
    write_obj(tmp_path / "box.obj", uv=face_uv(), mtl="box.mtl")
    loaded = read_mesh(tmp_path / "box.obj", "mm")
    m = loaded.mesh
    assert loaded.color_source == "texture" and not loaded.warnings
    assert Path(m.texture_file) == (tmp_path / "skin.png").resolve() and m.uv is not None
    assert triangles(m) == REFERENCE
    # baked vertex colours and the texture lookup sample_surface does agree with the quadrants
    want = {tuple(c) for c in QUADRANTS.values()}
    assert {tuple(c) for c in m.colors} <= want
    _, cols = sample_surface(m.vertices, m.faces, 500, np.random.default_rng(0), m.colors, m.uv, loaded.texture)
    assert {tuple(np.rint(c * 255).astype(int)) for c in cols} <= want
    # each side has its quadrant's colour: side 1 (faces 2, 3) is green
    side = m.faces[2:4].reshape(-1)
    assert (m.colors[side] == (0, 255, 0)).all()


def test_glb_texture_is_baked_or_written_to_texture_dir(tmp_path):
    mat = trimesh.visual.material.PBRMaterial(baseColorTexture=texture_image(), baseColorFactor=[255, 255, 255, 255])
    soup_with_texture_visual(mat).export(tmp_path / "tex.glb")
    baked = read_mesh(tmp_path / "tex.glb", "mm")
    assert baked.color_source == "texture-baked" and baked.mesh.texture_file is None
    assert baked.texture is not None and baked.texture.shape == (8, 8, 3)
    assert triangles(baked.mesh) == REFERENCE
    green = baked.mesh.faces[2:4].reshape(-1)
    assert (baked.mesh.colors[green] == (0, 255, 0)).all()  # glTF's v points down; trimesh flips it back
    kept = read_mesh(tmp_path / "tex.glb", "mm", texture_dir=tmp_path / "textures")
    assert kept.color_source == "texture" and Path(kept.mesh.texture_file).is_file()
    assert (np.asarray(Image.open(kept.mesh.texture_file).convert("RGB")) == baked.texture).all()
    # a base colour factor tints the texture (glTF: base colour = texture x factor)
    mat = trimesh.visual.material.PBRMaterial(baseColorTexture=texture_image(), baseColorFactor=[128, 255, 255, 255])
    soup_with_texture_visual(mat).export(tmp_path / "tint.glb")
    tint = read_mesh(tmp_path / "tint.glb", "mm").mesh
    assert (tint.colors[tint.faces[0:2].reshape(-1)] == (128, 0, 0)).all()  # red side at half red


def test_a_missing_texture_is_a_warning_and_a_uniform_colour(tmp_path):
    (tmp_path / "box.mtl").write_text("newmtl skin\nKd 0.2 0.4 0.6\nmap_Kd gone.png\n")
    write_obj(tmp_path / "box.obj", uv=face_uv(), mtl="box.mtl")
    with pytest.warns(MeshFormatWarning, match="gone.png"):
        m = load_mesh(tmp_path / "box.obj", "mm")
    assert m.texture_file is None and (m.colors == (51, 102, 153)).all()  # the material's Kd
    write_ply(tmp_path / "t.ply", V_MM, F, uv=np.zeros((8, 2)), texture_file="absent.png")
    loaded = read_mesh(tmp_path / "t.ply", "mm")
    assert loaded.color_source == "uniform" and "absent.png" in loaded.warnings[0]
    assert loaded.mesh.texture_file is None and (loaded.mesh.colors == DEFAULT_COLOR).all()
    write_obj(tmp_path / "nomtl.obj", mtl="nowhere.mtl")
    assert "nowhere.mtl" in read_mesh(tmp_path / "nomtl.obj", "mm").warnings[0]
    # a glTF whose image file is gone: its base colour factor instead
    mat = trimesh.visual.material.PBRMaterial(baseColorTexture=texture_image(), baseColorFactor=[10, 20, 30, 255])
    doc = json.loads(soup_with_texture_visual(mat).export(file_type="gltf", embed_buffers=True)["model.gltf"])
    doc["images"] = [{"uri": "gone.png"}]
    (tmp_path / "ext.gltf").write_text(json.dumps(doc))
    loaded = read_mesh(tmp_path / "ext.gltf", "mm")
    assert loaded.color_source == "material" and "gone.png" in loaded.warnings[0]
    assert (loaded.mesh.colors == (10, 20, 30)).all() and triangles(loaded.mesh) == REFERENCE


# ----------------------------------------------------------------------------- refusals
def test_broken_files_are_refused_with_the_file_and_the_reason(tmp_path):
    cases = {}
    cases["missing.ply"] = (None, "no such file")
    (tmp_path / "cloud.xyz").write_text("0 0 0\n")
    cases["cloud.xyz"] = (None, "unsupported format")
    (tmp_path / "points.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    cases["points.obj"] = (None, "no triangles")
    (tmp_path / "empty.obj").write_text("")
    cases["empty.obj"] = (None, "no triangles")
    (tmp_path / "junk.stl").write_bytes(b"this is not an stl")
    cases["junk.stl"] = (None, "")
    (tmp_path / "junk.glb").write_bytes(b"glTF\x02\x00\x00\x00garbage")
    cases["junk.glb"] = (None, "")
    v = V_MM.copy()
    v[3] = np.nan
    write_ply(tmp_path / "nan.ply", v, F)
    cases["nan.ply"] = (None, "NaN")
    write_ply(tmp_path / "cloud.ply", V_MM, np.zeros((0, 3), np.int64))
    cases["cloud.ply"] = (None, "no triangles")
    flat = np.zeros((3, 3))
    write_ply(tmp_path / "flat.ply", flat, np.array([[0, 1, 2]]))
    cases["flat.ply"] = (None, "positive area")
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1 2\n")
    cases["bad.ply"] = (None, "malformed PLY")
    for name, (_, reason) in cases.items():
        with pytest.raises(MeshLoadError) as err:
            read_mesh(tmp_path / name, "mm")
        assert err.value.path == tmp_path / name and name in str(err.value), name
        assert reason.lower() in err.value.reason.lower(), (name, err.value.reason)
    with pytest.raises(ValueError, match="unit"):
        read_mesh(tmp_path / "nan.ply", "cm")  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- normalisation
def test_normalize_centres_on_the_bounding_box_and_reports_the_offset():
    shift_m = np.array([0.010, -0.005, 0.003])
    soup = Mesh(
        V_MM[F].reshape(-1, 3) / 1000.0 + shift_m, np.arange(36).reshape(-1, 3), colors=np.zeros((36, 3), np.uint8)
    )
    m, norm = normalize_mesh(soup, "mm")
    np.testing.assert_allclose(norm.offset_m, -shift_m, atol=1e-12)
    np.testing.assert_allclose(norm.offset_mm, -shift_m * 1000, atol=1e-9)
    np.testing.assert_allclose(m.vertices.min(0) + m.vertices.max(0), 0.0, atol=1e-12)
    np.testing.assert_allclose(norm.size_m, [0.04, 0.03, 0.02], atol=1e-12)
    assert norm.n_welded == 28 and len(m.vertices) == 8 and triangles(m) == REFERENCE


def test_a_size_that_does_not_fit_the_unit_is_refused_with_the_unit_that_would():
    mm_as_m = Mesh(V_MM * 2.5, F)  # 100 x 75 x 50 "metres": a 10 cm object in millimetres
    with pytest.raises(MeshSizeError, match=r"millimetres\? \(then pass unit='mm'\)"):
        normalize_mesh(mm_as_m, "m")
    m_as_mm = Mesh(V_MM / 1000.0 * 1e-3, F)  # a 5 cm object in metres, declared mm: 0.05 mm
    with pytest.raises(MeshSizeError, match=r"metres\? \(then pass unit='m'\)"):
        normalize_mesh(m_as_mm, "mm")
    with pytest.raises(MeshSizeError, match="outside the plausible"):
        normalize_mesh(Mesh(V_MM * 1e6, F), "m")  # no unit fits: no hint
    normalize_mesh(Mesh(V_MM / 1000.0, F), "mm")  # 5.4 cm: fine


def test_ply_and_plain_obj_need_no_trimesh_and_the_others_say_which_extra_does(tmp_path):
    write_ply(tmp_path / "box.ply", V_MM, F)
    (tmp_path / "box.stl").write_bytes(b"")
    write_obj(tmp_path / "box.obj", with_colors=True, mtl="box.mtl")
    code = textwrap.dedent(
        f"""
        import sys
        from importlib.abc import MetaPathFinder
        class Block(MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in ("trimesh", "scipy", "torch"):
                    raise ImportError(name)
        sys.meta_path.insert(0, Block())
        from dclpose.objects.mesh_formats import read_mesh
        m = read_mesh({str(tmp_path / "box.ply")!r}, "mm").mesh
        assert len(m.faces) == 12
        obj = read_mesh({str(tmp_path / "box.obj")!r}, "mm")  # numpy's OBJ reader: no materials
        assert len(obj.mesh.faces) == 12 and obj.color_source == "vertex" and "trimesh" in obj.warnings[0]
        try:
            read_mesh({str(tmp_path / "box.stl")!r}, "mm")
        except ImportError as e:
            print(e)
        """
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "trimesh" in out.stdout and "train" in out.stdout


def test_load_mesh_issues_no_warning_for_a_clean_file(tmp_path):
    write_ply(tmp_path / "box.ply", V_MM, F, colors=COLORS)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        m = load_mesh(tmp_path / "box.ply", "mm")
    np.testing.assert_allclose(np.sort(m.vertices, axis=0), np.sort(V_MM / 1000.0, axis=0))
