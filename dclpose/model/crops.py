"""A cache of training crops: every usable target of a BOP split, cut out once.

Decoding three 640 x 480 PNGs per sample costs more than a training step's data budget on two
cores, so each target's RGB, raw depth and visible mask are cropped around its visible box (with a
margin) once and kept in one pickle per split. The crops keep the full image's K and their
offset, so `dclpose.core.preprocess.preprocess_crop` sees exactly what it would see at serving time.
"""

from __future__ import annotations

import logging
import os
import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from dclpose.core.bop.scene import BopSplit
from dclpose.core.preprocess import ObservedCloud, depth_to_metres, preprocess_crop

log = logging.getLogger(__name__)

CACHE_VERSION = 2


@dataclass
class Crop:
    """One target cut out of its frame (arrays are the crop; K is the full image's)."""

    scene_id: int
    im_id: int
    gt_idx: int
    obj_id: int
    rgb: np.ndarray  # (h, w, 3) uint8
    depth: np.ndarray  # (h, w) uint16 raw units
    depth_scale_mm: float
    mask_visib: np.ndarray  # (h, w) bool
    K: np.ndarray  # (3, 3)
    offset_xy: tuple[int, int]
    R: np.ndarray  # (3, 3) object -> camera
    t_m: np.ndarray  # (3,)
    visib_fract: float
    image_wh: tuple[int, int] = (640, 480)  # the full frame's size, px (MSPD scales with width)

    def depth_m(self) -> np.ndarray:
        """The crop's depth in metres (float64; ``dclpose.core.preprocess.depth_to_metres``)."""
        return depth_to_metres(self.depth, self.depth_scale_mm)

    def observe(self, diameter_m: float, n_points: int, seed: int = 0) -> ObservedCloud:
        """``preprocess_crop`` of the crop as it is (no augmentation), from its depth in metres."""
        depth_m, K, xy = self.depth_m(), self.K, self.offset_xy
        return preprocess_crop(self.rgb, depth_m, 1000.0, self.mask_visib, K, diameter_m, n_points, xy, seed)


def padded_box(bbox_xywh, shape_hw, margin: float = 0.15, min_margin_px: int = 4):
    """Returns (x0, y0, x1, y1) of a box grown by margin x its size, clipped to the image."""
    x, y, w, h = bbox_xywh
    m = max(min_margin_px, int(round(margin * max(w, h))))
    H, W = shape_hw
    return max(0, x - m), max(0, y - m), min(W, x + w + m), min(H, y + h + m)


def extract_crops(
    root: Path,
    split: str,
    min_visib_fract: float = 0.1,
    min_px_visib: int = 100,
    obj_ids: list[int] | None = None,
    progress: bool = True,
) -> list[Crop]:
    """Returns the crops of every target with enough visible pixels in a BOP split."""
    bop = BopSplit(root, split)
    targets = [
        t
        for t in bop.targets(obj_ids=obj_ids, min_visib_fract=min_visib_fract)
        if t.info is None or t.info.px_count_visib >= min_px_visib
    ]
    by_image: dict[tuple[int, int], list] = {}
    for t in targets:
        by_image.setdefault((t.scene_id, t.im_id), []).append(t)
    crops = []
    for (scene_id, im_id), ts in tqdm(by_image.items(), desc=f"crops {split}", unit="image", disable=not progress):
        scene = bop.scene(scene_id)
        rgb, depth, cam = scene.rgb(im_id), scene.depth_raw(im_id), scene.camera(im_id)
        for t in ts:
            mask = scene.mask_visib(im_id, t.gt_idx)
            x0, y0, x1, y1 = padded_box(t.info.bbox_visib_xywh, mask.shape)
            crops.append(
                Crop(
                    scene_id,
                    im_id,
                    t.gt_idx,
                    t.obj_id,
                    rgb[y0:y1, x0:x1].copy(),
                    depth[y0:y1, x0:x1].copy(),
                    float(cam.depth_scale_mm),
                    mask[y0:y1, x0:x1].copy(),
                    cam.K,
                    (x0, y0),
                    t.pose.R,
                    t.pose.t_m,
                    float(t.info.visib_fract),
                    (mask.shape[1], mask.shape[0]),
                )
            )
    return crops


def load_or_build_crops(root: Path, split: str, cache_dir: Path | None = None, **kw) -> list[Crop]:
    """Returns the split's crops, from `<root>/<split>/crops_cache.pkl` when it is up to date."""
    cache = Path(cache_dir or Path(root) / split) / "crops_cache.pkl"
    key = {"version": CACHE_VERSION, **{k: v for k, v in kw.items() if k != "progress"}}
    if cache.is_file():
        try:
            with open(cache, "rb") as f:
                stored = pickle.load(f)
        except (pickle.UnpicklingError, ImportError, AttributeError, EOFError) as e:
            # a cache written by another layout of the package (e.g. before the dclpose namespace) or
            # a truncated file: rebuilt, never fatal
            log.warning("%s is unreadable (%s: %s); rebuilding it", cache, type(e).__name__, e)
            stored = {}
        if stored.get("key") == key:
            return stored["crops"]
    crops = extract_crops(root, split, **kw)
    tmp = cache.with_name(f".{cache.name}.{os.getpid()}.tmp")  # per process: builders may race (DDP ranks)
    try:
        with open(tmp, "wb") as f:
            pickle.dump({"key": key, "crops": crops}, f, protocol=pickle.HIGHEST_PROTOCOL)
        tmp.replace(cache)
    finally:
        tmp.unlink(missing_ok=True)
    return crops
