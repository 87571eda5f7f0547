"""One synthetic BOP scene: objects dropped on a textured plane, seen from several cameras.

A scene is simulated once (objects and distractors fall and settle), then rendered from
`frames_per_scene` random viewpoints. Every object of the scene is listed in scene_gt.json for
every frame (BOP style), visible or not; scene_gt_info.json says how much of it is visible.

Options for realistic test splits (all off by default; a config without them renders exactly
what it did before, random stream included):
- `depth_noise`: the sensor model of synth.noise, given the frame's rgb (dark/specular holes);
  scene_gt_info's px_count_valid then counts the pixels with a (noisy) depth measurement.
- `mask_noise`: mask_visib/ holds segmenter-like masks (synth.masks.corrupt_mask, bleeding onto
  pixels with depth and onto touching objects); the exact visible masks go to mask_visib_gt/
  and scene_gt_info.json is still computed from them. mask/ stays the full silhouette.
- `camera_variety`: per scene (or frame) a vertical FOV, a resolution, an off-centre principal
  point and a camera distance range; K is per image in scene_camera.json, which also gets each
  image's "width" and "height".
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import pybullet as p
import pybullet_data

from dclpose.core.bop._io import bop_json_text, load_json
from dclpose.core.bop.scene import (
    CameraInfo,
    GtInfo,
    GtPose,
    write_scene_camera,
    write_scene_gt,
    write_scene_gt_info,
)
from dclpose.core.camera import project_points
from dclpose.core.fileio import atomic_write_text
from dclpose.core.imageio import write_depth, write_mask, write_rgb
from dclpose.synth.masks import MaskNoise, corrupt_mask, dilate
from dclpose.synth.noise import DepthNoise, apply_depth_noise, jitter_colors
from dclpose.synth.render import Light, PinholeCamera, look_at, render

PLANE_TEXTURES = ("checker_blue.png", "tex256.png", "uvmap.png", "checker_grid.jpg", "cube.png")


@dataclass(frozen=True)
class CameraVariety:
    """Cameras other than the default one, drawn per scene (or per frame).

    Attributes:
        fov_v_deg: range of the vertical field of view, degrees (uniform).
        resolutions: (width, height) choices, drawn with equal probability.
        pp_shift_fract: the principal point moves off the renderer's centre by up to this fraction
            of the width (x) and height (y), uniform, in whole pixels.
        distance_m: range of the camera's distance to the scene centre, metres (replaces
            SceneConfig.distance_m).
        per_frame: draw the intrinsics per frame instead of once per scene.
    """

    fov_v_deg: tuple[float, float] = (40.0, 70.0)
    resolutions: tuple[tuple[int, int], ...] = ((640, 480), (1280, 720))
    pp_shift_fract: float = 0.05
    distance_m: tuple[float, float] = (0.3, 1.5)
    per_frame: bool = False


@dataclass(frozen=True)
class Intrinsics:
    """One drawn camera: image size, vertical field of view and principal point shift (px)."""

    width: int
    height: int
    fov_v_deg: float
    pp_shift_px: tuple[int, int] = (0, 0)


def draw_intrinsics(variety: CameraVariety, rng: np.random.Generator) -> Intrinsics:
    """Returns a random camera of the variety."""
    W, H = variety.resolutions[int(rng.integers(len(variety.resolutions)))]
    fov = float(rng.uniform(*variety.fov_v_deg))
    mx, my = int(variety.pp_shift_fract * W), int(variety.pp_shift_fract * H)
    shift = (int(rng.integers(-mx, mx + 1)), int(rng.integers(-my, my + 1)))
    return Intrinsics(int(W), int(H), fov, shift)


@dataclass(frozen=True)
class SceneConfig:
    """How scenes are built and rendered (lengths in metres, angles in degrees)."""

    width: int = 640
    height: int = 480
    fov_v_deg: float = 43.6  # fx = fy ~ 600 px at 640 x 480, like a Kinect / RealSense
    frames_per_scene: int = 10
    objects_per_scene: tuple[int, int] = (3, 6)
    distractors_per_scene: tuple[int, int] = (0, 4)
    distance_m: tuple[float, float] = (0.4, 1.2)
    elevation_deg: tuple[float, float] = (15.0, 80.0)
    drop_radius_m: float = 0.15
    depth_scale_mm: float = 0.1  # uint16 units, as YCB-V: 0.1 mm per unit (max 6.5 m)
    depth_noise: DepthNoise | None = None
    color_jitter: float = 0.0  # 0 = off; else the strength of brightness/contrast/tint jitter
    min_visib_px: int = 0
    mask_noise: MaskNoise | None = None  # segmenter-like mask_visib (exact ones in mask_visib_gt/)
    camera_variety: CameraVariety | None = None  # None: every frame uses width, height, fov_v_deg


@dataclass(frozen=True)
class SimObject:
    """What a worker needs to place one object: its OBJ (metres), colour and mesh for silhouettes."""

    obj_path: Path
    rgba: tuple[float, float, float, float]  # multiplies the texture where the OBJ has one
    vertices_m: np.ndarray
    faces: np.ndarray

    @staticmethod
    def from_mesh(obj_path: Path, vertices_m: np.ndarray, faces: np.ndarray, colors: np.ndarray | None):
        """Uniformly coloured meshes render in their colour; textured (or varied) ones in white light."""
        rgba = (1.0, 1.0, 1.0, 1.0)
        if colors is not None and len(colors) and np.ptp(colors, axis=0).max() == 0:
            rgba = (*(np.asarray(colors[0], np.float64) / 255.0).tolist(), 1.0)
        return SimObject(Path(obj_path), rgba, np.asarray(vertices_m, np.float64), np.asarray(faces))


@dataclass
class _Body:
    body_id: int
    obj_id: int
    vertices_m: np.ndarray
    faces: np.ndarray


def _rotation_from_quat_xyzw(q) -> np.ndarray:
    return np.asarray(p.getMatrixFromQuaternion(q), np.float64).reshape(3, 3)


def _random_quat_xyzw(rng: np.random.Generator) -> list[float]:
    q = rng.normal(size=4)
    return (q / np.linalg.norm(q)).tolist()


class SceneBuilder:
    """Builds, settles and renders one scene in its own pybullet DIRECT client."""

    def __init__(self, cfg: SceneConfig, sim_meshes: dict[int, SimObject], rng: np.random.Generator):
        self.cfg, self.rng = cfg, rng
        self.sim_meshes = sim_meshes
        self.client = p.connect(p.DIRECT)
        self.bodies: list[_Body] = []
        self.plane_id: int | None = None

    def close(self) -> None:
        p.disconnect(self.client)

    def build(self) -> None:
        """Drops a random subset of objects and distractors on a textured plane and lets them settle."""
        c, rng, cfg = self.client, self.rng, self.cfg
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        plane = p.loadURDF("plane.urdf", physicsClientId=c)
        self.plane_id = plane
        tex = p.loadTexture(str(rng.choice(PLANE_TEXTURES)), physicsClientId=c)
        tint = [*(0.5 + 0.5 * rng.random(3)), 1.0]
        p.changeVisualShape(plane, -1, textureUniqueId=tex, rgbaColor=tint, physicsClientId=c)

        n_obj = int(rng.integers(cfg.objects_per_scene[0], cfg.objects_per_scene[1] + 1))
        obj_ids = rng.choice(sorted(self.sim_meshes), size=min(n_obj, len(self.sim_meshes)), replace=False)
        for k, obj_id in enumerate(sorted(int(o) for o in obj_ids)):
            sim = self.sim_meshes[obj_id]
            vis = p.createVisualShape(
                p.GEOM_MESH, fileName=str(sim.obj_path), rgbaColor=list(sim.rgba), physicsClientId=c
            )
            col = p.createCollisionShape(p.GEOM_MESH, fileName=str(sim.obj_path), physicsClientId=c)
            body = self._drop(0.2, col, vis, k)
            p.changeDynamics(body, -1, lateralFriction=0.8, physicsClientId=c)
            self.bodies.append(_Body(body, obj_id, sim.vertices_m, sim.faces))
        n_dis = int(rng.integers(cfg.distractors_per_scene[0], cfg.distractors_per_scene[1] + 1))
        for k in range(n_dis):
            self._add_distractor(len(self.bodies) + k)
        for _ in range(480):  # 2 s at 240 Hz is enough for everything to come to rest
            p.stepSimulation(physicsClientId=c)

    def _drop(self, mass: float, col: int, vis: int, k: int) -> int:
        """Adds the k-th dropped body (0.1 + 0.12 k m up, at a random place and turn) and returns its id."""
        xy = self.rng.uniform(-self.cfg.drop_radius_m, self.cfg.drop_radius_m, size=2)
        return p.createMultiBody(
            mass,
            col,
            vis,
            basePosition=[float(xy[0]), float(xy[1]), 0.1 + 0.12 * k],
            baseOrientation=_random_quat_xyzw(self.rng),
            physicsClientId=self.client,
        )

    def _add_distractor(self, k: int) -> None:
        c, rng = self.client, self.rng
        kind = rng.choice([p.GEOM_BOX, p.GEOM_SPHERE, p.GEOM_CYLINDER])
        size = rng.uniform(0.015, 0.04)
        if kind == p.GEOM_BOX:
            he = rng.uniform(0.01, 0.05, size=3).tolist()
            vis = p.createVisualShape(kind, halfExtents=he, rgbaColor=[*rng.random(3), 1], physicsClientId=c)
            col = p.createCollisionShape(kind, halfExtents=he, physicsClientId=c)
        elif kind == p.GEOM_SPHERE:
            vis = p.createVisualShape(kind, radius=size, rgbaColor=[*rng.random(3), 1], physicsClientId=c)
            col = p.createCollisionShape(kind, radius=size, physicsClientId=c)
        else:
            h = rng.uniform(0.03, 0.1)
            vis = p.createVisualShape(kind, radius=size, length=h, rgbaColor=[*rng.random(3), 1], physicsClientId=c)
            col = p.createCollisionShape(kind, radius=size, height=h, physicsClientId=c)
        self._drop(0.1, col, vis, k)

    def object_poses_world(self) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """Returns [(obj_id, R_m2w, t_m2w_m)]: the link frame is the model frame (see objects.py)."""
        out = []
        for b in self.bodies:
            pos, quat = p.getBasePositionAndOrientation(b.body_id, physicsClientId=self.client)
            out.append((b.obj_id, _rotation_from_quat_xyzw(quat), np.asarray(pos, np.float64)))
        return out

    def random_camera(self, intrinsics: Intrinsics | None = None) -> PinholeCamera:
        """Returns a camera 0.4-1.2 m from the scene centre at a random azimuth and elevation.

        With `intrinsics` (camera variety), that image size, FOV and principal point, at the
        variety's distance range.
        """
        cfg, rng = self.cfg, self.rng
        centre = np.mean([t for _, _, t in self.object_poses_world()], axis=0)
        target = centre + rng.normal(scale=0.03, size=3)
        dist_range = cfg.distance_m if cfg.camera_variety is None else cfg.camera_variety.distance_m
        dist = rng.uniform(*dist_range)
        elev = np.deg2rad(rng.uniform(*cfg.elevation_deg))
        azim = rng.uniform(0, 2 * np.pi)
        eye = target + dist * np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
        R_w2c, _ = look_at(eye, target)
        roll = np.deg2rad(rng.uniform(-15, 15))  # a hand-held camera is rarely level
        Rz = np.array([[np.cos(roll), -np.sin(roll), 0], [np.sin(roll), np.cos(roll), 0], [0, 0, 1]])
        R_w2c = Rz @ R_w2c
        if intrinsics is None:
            return PinholeCamera(cfg.width, cfg.height, cfg.fov_v_deg, R_w2c, -R_w2c @ eye)
        return PinholeCamera(
            intrinsics.width,
            intrinsics.height,
            intrinsics.fov_v_deg,
            R_w2c,
            -R_w2c @ eye,
            pp_shift_px=intrinsics.pp_shift_px,
        )

    def random_light(self) -> Light:
        rng = self.rng
        d = rng.normal(size=3)
        d[2] = abs(d[2]) + 0.5
        return Light(
            direction=tuple(d),
            color=tuple(0.8 + 0.2 * rng.random(3)),
            ambient=float(rng.uniform(0.4, 0.8)),
            diffuse=float(rng.uniform(0.2, 0.6)),
            specular=float(rng.uniform(0.0, 0.2)),
            shadow=bool(rng.random() < 0.7),
        )


def silhouette(vertices_cam_m: np.ndarray, faces: np.ndarray, K: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Returns the (H, W) bool mask of the whole projected mesh, occlusion ignored (BOP `mask`)."""
    H, W = shape
    mask = np.zeros((H, W), np.uint8)
    in_front = vertices_cam_m[:, 2] > 1e-3
    uv = project_points(np.where(in_front[:, None], vertices_cam_m, 1.0), K)
    shift = 4  # sub-pixel precision for cv2's fixed-point rasteriser
    pts = np.round(uv * (1 << shift)).astype(np.int64)
    tri_ok = in_front[faces].all(axis=1)
    tri = pts[faces[tri_ok]]
    lo, hi = tri.min(axis=1), tri.max(axis=1)
    on_image = (hi[:, 0] >= 0) & (hi[:, 1] >= 0) & (lo[:, 0] < W << shift) & (lo[:, 1] < H << shift)
    for t in tri[on_image].astype(np.int32):
        cv2.fillConvexPoly(mask, t, 1, lineType=cv2.LINE_8, shift=shift)
    return mask.astype(bool)


def _bbox_xywh(mask: np.ndarray) -> tuple[int, int, int, int]:
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return (-1, -1, -1, -1)
    return (int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1))


def _mask_rng(seed_seq: np.random.SeedSequence) -> np.random.Generator:
    """A stream of its own for mask corruption: the frames do not depend on the mask settings."""
    return np.random.default_rng(np.random.SeedSequence(seed_seq.entropy, spawn_key=(*seed_seq.spawn_key, 0x6D41534B)))


def segmenter_masks(
    visib: list[np.ndarray],
    seg: np.ndarray,
    body_ids: list[int],
    depth_m: np.ndarray,
    noise: MaskNoise,
    rng: np.random.Generator,
    ignore_ids: tuple[int, ...] = (),
) -> list[np.ndarray]:
    """Returns a corrupted copy of each visible mask (empty ones stay empty).

    Uses what the frame knows: a mask may bleed only onto pixels with depth (not the void beyond
    the table), and its neighbour blobs are the visible pixels of the other bodies (annotated
    objects and distractors; not the table, `ignore_ids`) that touch it.
    """
    allowed = depth_m > 0
    out = []
    for v, own in zip(visib, body_ids):
        if not v.any():
            out.append(v.copy())
            continue
        ring = dilate(v, 3) & ~v  # bodies within corrupt_mask's 2 px contact distance
        ids = {int(i) for i in np.unique(seg[ring])} - {int(own), -1, *ignore_ids}
        neighbours = [seg == i for i in sorted(ids)]
        out.append(corrupt_mask(v, noise, rng, allowed=allowed, neighbours=neighbours))
    return out


def _add_image_sizes(path: Path, sizes: dict[int, tuple[int, int]]) -> None:
    """Adds each image's "width" and "height" to scene_camera.json (extra keys BOP readers ignore)."""
    content = {int(k): v for k, v in load_json(path).items()}
    for im_id, (W, H) in sizes.items():
        content[int(im_id)]["width"], content[int(im_id)]["height"] = int(W), int(H)
    atomic_write_text(path, bop_json_text(content))


def render_scene(
    scene_dir: Path, cfg: SceneConfig, sim_meshes, seed_seq: np.random.SeedSequence, first_im_id: int = 0, on_frame=None
) -> int:
    """Builds one scene, renders its frames into `scene_dir` in the BOP layout; returns the frame count.

    scene_gt_info.json is written last, so its presence marks a complete scene.
    """
    rng = np.random.default_rng(seed_seq)
    mask_rng = _mask_rng(seed_seq) if cfg.mask_noise is not None else None
    subs = ["rgb", "depth", "mask", "mask_visib"] + (["mask_visib_gt"] if cfg.mask_noise is not None else [])
    for sub in subs:
        (scene_dir / sub).mkdir(parents=True, exist_ok=True)
    builder = SceneBuilder(cfg, sim_meshes, rng)
    try:
        builder.build()
        poses_w = builder.object_poses_world()
        variety = cfg.camera_variety
        intr = draw_intrinsics(variety, rng) if variety is not None else None
        cameras: dict[int, CameraInfo] = {}
        gts: dict[int, list[GtPose]] = {}
        infos: dict[int, list[GtInfo]] = {}
        sizes: dict[int, tuple[int, int]] = {}
        for k in range(cfg.frames_per_scene):
            im_id = first_im_id + k
            if variety is not None and variety.per_frame and k > 0:
                intr = draw_intrinsics(variety, rng)
            cam = builder.random_camera(intr)
            rgb, depth_clean, seg = render(cam, builder.random_light(), builder.client)
            depth_m = depth_clean
            if cfg.depth_noise is not None:  # the sensor's depth, holes on dark/specular rgb included
                depth_m = apply_depth_noise(depth_clean, cfg.depth_noise, rng, rgb=rgb)
            K = cam.K
            gts[im_id], infos[im_id] = [], []
            visibs = [seg == body.body_id for body in builder.bodies]
            given = visibs
            if cfg.mask_noise is not None:
                assert mask_rng is not None  # made with the mask noise
                given = segmenter_masks(
                    visibs,
                    seg,
                    [b.body_id for b in builder.bodies],
                    depth_clean,
                    cfg.mask_noise,
                    mask_rng,
                    ignore_ids=() if builder.plane_id is None else (builder.plane_id,),
                )
            for gt_idx, (body, (obj_id, R_m2w, t_m2w)) in enumerate(zip(builder.bodies, poses_w)):
                R = cam.R_w2c @ R_m2w
                t = cam.R_w2c @ t_m2w + cam.t_w2c_m
                visib = visibs[gt_idx]
                name = f"{im_id:06d}_{gt_idx:06d}.png"
                full = silhouette(body.vertices_m @ R.T + t, body.faces, K, depth_m.shape) | visib
                write_mask(scene_dir / "mask" / name, full)
                write_mask(scene_dir / "mask_visib" / name, given[gt_idx])
                if cfg.mask_noise is not None:
                    write_mask(scene_dir / "mask_visib_gt" / name, visib)
                n_all, n_visib = int(full.sum()), int(visib.sum())
                gts[im_id].append(GtPose(obj_id=obj_id, R=R, t_m=t))
                infos[im_id].append(
                    GtInfo(
                        bbox_obj_xywh=_bbox_xywh(full),
                        bbox_visib_xywh=_bbox_xywh(visib),
                        px_count_all=n_all,
                        px_count_valid=int((full & (depth_m > 0)).sum()),
                        px_count_visib=n_visib,
                        visib_fract=n_visib / n_all if n_all else 0.0,
                    )
                )
            if cfg.color_jitter > 0:
                rgb = jitter_colors(rgb, cfg.color_jitter, rng)
            depth_units = np.round(depth_m * 1000.0 / cfg.depth_scale_mm)
            write_rgb(scene_dir / "rgb" / f"{im_id:06d}.png", rgb)
            write_depth(scene_dir / "depth" / f"{im_id:06d}.png", np.clip(depth_units, 0, 65535).astype(np.uint16))
            cameras[im_id] = CameraInfo(K=K, depth_scale_mm=cfg.depth_scale_mm, R_w2c=cam.R_w2c, t_w2c_m=cam.t_w2c_m)
            sizes[im_id] = (cam.width, cam.height)
            if on_frame is not None:
                on_frame()
        write_scene_camera(scene_dir / "scene_camera.json", cameras)
        if variety is not None:
            _add_image_sizes(scene_dir / "scene_camera.json", sizes)
        write_scene_gt(scene_dir / "scene_gt.json", gts)
        write_scene_gt_info(scene_dir / "scene_gt_info.json", infos)
    finally:
        builder.close()
    return cfg.frames_per_scene


def with_size(cfg: SceneConfig, width: int, height: int) -> SceneConfig:
    """Returns cfg at another image size with the same field of view."""
    return replace(cfg, width=width, height=height)
