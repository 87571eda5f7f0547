"""Tiny BOP datasets on disk, written WITHOUT dclpose.core's writers (raw JSON, raw PLY bytes, cv2),
so reader tests are not circular. Layouts follow real YCB-V / LM-O folders.

    info = write_ycbv_like(tmp_path / "ycbv")   # depth_scale 0.1, textured models
    info = write_lmo_like(tmp_path / "lmo")     # depth_scale 1.0, vertex-coloured models

``BopFixture`` holds what was written (millimetres, raw PNG values) for the tests to compare.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from mesh_fixtures import box_mesh_mm

H, W = 24, 32
K = [1066.778, 0.0, 15.5, 0.0, 1067.487, 11.5, 0.0, 0.0, 1.0]


def rot(axis, angle_deg) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    th = np.deg2rad(angle_deg)
    return np.eye(3) + np.sin(th) * k + (1 - np.cos(th)) * k @ k


def write_raw_ply(path: Path, v, f, props: dict, texture_file: str | None = None) -> None:
    """Binary little-endian PLY like BOP's models: x y z [+ props], faces 'list uchar int'."""
    v = np.asarray(v, np.float32)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    fields += [(name, arr.dtype.newbyteorder("<").str) for name, arr in props.items()]
    rec = np.empty(len(v), np.dtype(fields))
    rec["x"], rec["y"], rec["z"] = v[:, 0], v[:, 1], v[:, 2]
    for name, arr in props.items():
        rec[name] = arr
    ply_types = {"f4": "float", "u1": "uchar"}
    lines = ["ply", "format binary_little_endian 1.0"]
    if texture_file:
        lines.append(f"comment TextureFile {texture_file}")
    lines.append(f"element vertex {len(v)}")
    lines += [f"property {ply_types[np.dtype(t).str[1:]]} {n}" for n, t in fields]
    lines += [f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    frec = np.empty(len(f), np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
    frec["n"], frec["i"] = 3, f
    path.write_bytes(("\n".join(lines) + "\n").encode() + rec.tobytes() + frec.tobytes())


@dataclass
class BopFixture:
    root: Path
    split: str
    scene_id: int
    im_ids: list
    depth_scale: float
    obj_ids: list
    cameras: dict = field(default_factory=dict)  # im_id -> raw scene_camera entry
    gts: dict = field(default_factory=dict)  # im_id -> raw scene_gt list (mm)
    gt_infos: dict = field(default_factory=dict)  # im_id -> raw scene_gt_info list
    rgb: dict = field(default_factory=dict)  # im_id -> HxWx3 uint8 RGB
    depth_png: dict = field(default_factory=dict)  # im_id -> HxW uint16
    masks: dict = field(default_factory=dict)  # (im_id, gt_idx) -> HxW bool
    masks_visib: dict = field(default_factory=dict)
    models_mm: dict = field(default_factory=dict)  # obj_id -> (vertices float32 mm, faces)
    models_info: dict = field(default_factory=dict)  # raw models_info.json
    targets: list = field(default_factory=list)  # raw test_targets_bop19.json

    @property
    def scene_dir(self) -> Path:
        return self.root / self.split / f"{self.scene_id:06d}"


def _dump(path: Path, content) -> None:
    path.write_text(json.dumps(content, indent=2))


def write_bop_dataset(
    root, *, split: str, scene_id: int, im_ids, obj_ids, depth_scale: float, textured: bool, seed: int = 0
) -> BopFixture:
    root = Path(root)
    rng = np.random.default_rng(seed)
    fx = BopFixture(root, split, scene_id, list(im_ids), depth_scale, list(obj_ids))
    sdir = fx.scene_dir
    for sub in ("rgb", "depth", "mask", "mask_visib"):
        (sdir / sub).mkdir(parents=True)

    # Models: obj_ids[0] a cylinder-like box with a continuous z symmetry, obj_ids[1] a box with
    # a discrete 180 deg symmetry about z whose axis is offset; sizes exactly representable.
    mdir = root / "models"
    mdir.mkdir(parents=True)
    sizes = {obj_ids[0]: (60.0, 60.0, 90.5), obj_ids[1]: (100.0, 50.25, 40.0)}
    for oid in obj_ids:
        v, f = box_mesh_mm(*sizes[oid])
        n = (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)
        props = {"nx": n[:, 0], "ny": n[:, 1], "nz": n[:, 2]}
        tex = None
        if textured:
            props["texture_u"] = ((v[:, 0] > 0) * 1.0).astype(np.float32)
            props["texture_v"] = ((v[:, 1] > 0) * 1.0).astype(np.float32)
            tex = f"obj_{oid:06d}.png"
            cv2.imwrite(str(mdir / tex), np.full((8, 8, 3), (0, 0, 255), np.uint8))  # red (BGR)
        else:
            col = rng.integers(0, 256, (len(v), 3)).astype(np.uint8)
            props.update(red=col[:, 0], green=col[:, 1], blue=col[:, 2])
        write_raw_ply(mdir / f"obj_{oid:06d}.ply", v, f, props, tex)
        fx.models_mm[oid] = (v, f)
        sx, sy, sz = sizes[oid]
        fx.models_info[str(oid)] = {
            "diameter": float(np.sqrt(sx * sx + sy * sy + sz * sz)),
            "min_x": -sx / 2,
            "min_y": -sy / 2,
            "min_z": -sz / 2,
            "size_x": sx,
            "size_y": sy,
            "size_z": sz,
        }
    fx.models_info[str(obj_ids[0])]["symmetries_continuous"] = [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]
    disc = np.eye(4)
    disc[:3, :3] = rot([0, 0, 1], 180)
    disc[:3, 3] = [20.0, -4.5, 0.0]
    fx.models_info[str(obj_ids[1])]["symmetries_discrete"] = [[float(round(x, 12)) + 0.0 for x in disc.reshape(-1)]]
    _dump(mdir / "models_info.json", fx.models_info)

    for k, im_id in enumerate(fx.im_ids):
        cam = {"cam_K": K, "depth_scale": depth_scale}
        if k == 0:
            cam["cam_R_w2c"] = rot([1, 2, 3], 30).reshape(-1).tolist()
            cam["cam_t_w2c"] = [100.5, -20.25, 700.0]
        fx.cameras[im_id] = cam
        gts, infos = [], []
        for gi, oid in enumerate(fx.obj_ids):
            R = rot([1, -1, 0.5], 25 + 40 * gi + 7 * k)
            t = [-30.25 + 10 * gi, 12.5 - k, 800.0 + 50.5 * gi]
            gts.append({"cam_R_m2c": R.reshape(-1).tolist(), "cam_t_m2c": t, "obj_id": oid})
            m = np.zeros((H, W), bool)
            m[2 + gi * 6 : 12 + gi * 6, 3 + k : 20 + k] = True
            mv = m.copy()
            mv[:, : 8 + k] = False
            if gi == 1:
                mv[:, : 18 + k] = False  # the second object is mostly occluded
            fx.masks[(im_id, gi)], fx.masks_visib[(im_id, gi)] = m, mv
            cv2.imwrite(str(sdir / "mask" / f"{im_id:06d}_{gi:06d}.png"), m.astype(np.uint8) * 255)
            cv2.imwrite(str(sdir / "mask_visib" / f"{im_id:06d}_{gi:06d}.png"), mv.astype(np.uint8) * 255)
            ys, xs = np.nonzero(m)
            yv, xv = np.nonzero(mv)
            infos.append(
                {
                    "bbox_obj": [int(xs.min()), int(ys.min()), int(np.ptp(xs) + 1), int(np.ptp(ys) + 1)],
                    "bbox_visib": [int(xv.min()), int(yv.min()), int(np.ptp(xv) + 1), int(np.ptp(yv) + 1)],
                    "px_count_all": int(m.sum()),
                    "px_count_valid": int(m.sum()),
                    "px_count_visib": int(mv.sum()),
                    "visib_fract": float(mv.sum() / m.sum()),
                }
            )
        fx.gts[im_id], fx.gt_infos[im_id] = gts, infos
        rgb = rng.integers(0, 256, (H, W, 3)).astype(np.uint8)
        cv2.imwrite(str(sdir / "rgb" / f"{im_id:06d}.png"), rgb[:, :, ::-1])
        depth = rng.integers(4000, 13000, (H, W)).astype(np.uint16)
        depth[0, :5] = 0
        cv2.imwrite(str(sdir / "depth" / f"{im_id:06d}.png"), depth)
        fx.rgb[im_id], fx.depth_png[im_id] = rgb, depth

    _dump(sdir / "scene_camera.json", {str(i): c for i, c in fx.cameras.items()})
    _dump(sdir / "scene_gt.json", {str(i): g for i, g in fx.gts.items()})
    _dump(sdir / "scene_gt_info.json", {str(i): g for i, g in fx.gt_infos.items()})
    # Targets: both objects in the first image, only the second object in the second.
    fx.targets = [
        {"im_id": fx.im_ids[0], "inst_count": 1, "obj_id": fx.obj_ids[0], "scene_id": scene_id},
        {"im_id": fx.im_ids[0], "inst_count": 1, "obj_id": fx.obj_ids[1], "scene_id": scene_id},
        {"im_id": fx.im_ids[1], "inst_count": 1, "obj_id": fx.obj_ids[1], "scene_id": scene_id},
    ]
    _dump(root / "test_targets_bop19.json", fx.targets)
    return fx


def write_ycbv_like(root) -> BopFixture:
    """YCB-V test layout: scene 48, images 1 and 2 (in 0.1 mm depth units), objects 13 and 16."""
    return write_bop_dataset(
        root, split="test", scene_id=48, im_ids=[1, 2], obj_ids=[13, 16], depth_scale=0.1, textured=True, seed=1
    )


def write_lmo_like(root) -> BopFixture:
    """LM-O test layout: scene 2, images 3 and 7 (mm depth), objects 1 and 10."""
    return write_bop_dataset(
        root, split="test", scene_id=2, im_ids=[3, 7], obj_ids=[1, 10], depth_scale=1.0, textured=False, seed=2
    )
