"""Training and evaluation samples: a cached crop through the shared preprocessing, plus augmentation.

Every sample goes through `dclpose.core.preprocess.preprocess_crop`, the same function the service
calls, so the network is trained on exactly the inputs it will be served.

Augmentations (training only; each has its own probability / strength in `Augment`):
- segmenter-like masks (`dclpose.synth.masks.corrupt_mask`, the function the `test_masks` split is made
  with, at about twice its strength: `MaskNoise()` averages ~12 % of mask pixels off the object
  where `MaskNoise.segmenter()` of the test split averages ~6 %): erosion, dilation all round,
  bleed on one side, a blob of the surroundings attached (neighbour bleed), holes — so bled-in
  background and neighbour points reach the network and the confidence head learns to
  down-weight them; rectangular occlusion of the mask;
- colour jitter and depth noise (the numpy functions of `dclpose.synth.noise`; the sensor preset with
  lateral jitter, dark/specular holes and disparity quantisation);
- pose perturbation: the centred observed cloud and the ground truth are rotated together by a
  small random rotation about the cloud's centre, widening the pose distribution.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from dclpose.core.objects import ObjectModel
from dclpose.core.preprocess import PreprocessError, normalise_model_points, normalise_translation, preprocess_crop
from dclpose.core.rotations import axis_angle_to_matrix
from dclpose.model.crops import Crop
from dclpose.synth.masks import MaskNoise, corrupt_mask
from dclpose.synth.noise import DepthNoise, apply_depth_noise, jitter_colors


@dataclass(frozen=True)
class Augment:
    """Training-time augmentation settings (probabilities in [0, 1])."""

    p_erode: float = 0.3
    max_erode_px: int = 3
    p_mask_noise: float = 0.0
    mask_noise: MaskNoise = MaskNoise()
    p_occlude: float = 0.3
    max_occlude_fract: float = 0.35
    color_jitter: float = 0.2
    p_depth_noise: float = 0.5
    depth_noise: DepthNoise = DepthNoise()
    rotate_deg: float = 15.0

    @staticmethod
    def none() -> Augment:
        return Augment(p_erode=0, p_occlude=0, color_jitter=0, p_depth_noise=0, rotate_deg=0)

    @staticmethod
    def realistic() -> Augment:
        """What the demo model is trained with: segmenter-like masks on 70 % of the samples (the
        rest keep the exact or eroded mask), sensor depth noise on half of them."""
        return Augment(p_mask_noise=0.7, depth_noise=DepthNoise.sensor())

    @staticmethod
    def masks_only() -> Augment:
        """Segmenter-like masks on every sample and nothing else (validation that looks like use)."""
        return Augment(p_erode=0, p_mask_noise=1.0, p_occlude=0, color_jitter=0, p_depth_noise=0, rotate_deg=0)


def _symmetry_set(obj: ObjectModel, s_max: int) -> tuple[np.ndarray, np.ndarray]:
    """Returns (R (s_max,3,3), t_norm (s_max,3)): the discrete set, identity-padded (continuous: identity)."""
    if obj.continuous:
        R, t = np.eye(3)[None], np.zeros((1, 3))
    else:
        R, t = obj.syms_R, obj.syms_t_m / obj.diameter_m
    if len(R) > s_max:
        raise ValueError(f"object {obj.obj_id} has {len(R)} discrete symmetries > s_max={s_max}")
    pad = s_max - len(R)
    return (
        np.concatenate([R, np.tile(np.eye(3), (pad, 1, 1))]).astype(np.float32),
        np.concatenate([t, np.zeros((pad, 3))]).astype(np.float32),
    )


class PoseDataset(Dataset):
    """Crops -> dicts of float32 tensors in the network's normalised units."""

    def __init__(
        self,
        crops: list[Crop],
        objects: dict[int, ObjectModel],
        n_obs: int,
        augment: Augment | None = None,
        seed: int = 0,
        min_valid_points: int = 32,
    ):
        self.crops = [c for c in crops if c.obj_id in objects]
        self.objects, self.n_obs = objects, n_obs
        self.augment = augment or Augment.none()
        self.seed, self.epoch = seed, 0
        self.min_valid_points = min_valid_points
        self.s_max = max(1 if o.continuous else len(o.syms_R) for o in objects.values())
        self.syms = {i: _symmetry_set(o, self.s_max) for i, o in objects.items()}
        self.model_norm = {i: normalise_model_points(o.points_m, o.diameter_m) for i, o in objects.items()}

    def __len__(self) -> int:
        return len(self.crops)

    def set_epoch(self, epoch: int) -> None:
        """Changes the augmentation and point sampling draw (deterministic per (seed, epoch, index))."""
        self.epoch = epoch

    def _augmented_inputs(self, crop: Crop, rng: np.random.Generator):
        a = self.augment
        rgb, mask = crop.rgb, crop.mask_visib
        depth_m = crop.depth_m()
        if a.p_mask_noise > 0 and rng.random() < a.p_mask_noise:
            mask = corrupt_mask(mask, a.mask_noise, rng, allowed=depth_m > 0)
        elif a.p_erode > 0 and rng.random() < a.p_erode:
            k = int(rng.integers(1, a.max_erode_px + 1))
            mask = cv2.erode(mask.astype(np.uint8), np.ones((2 * k + 1,) * 2, np.uint8)).astype(bool)
        if a.p_occlude > 0 and rng.random() < a.p_occlude:
            ys, xs = np.nonzero(mask)
            if len(xs):
                h = int((ys.max() - ys.min() + 1) * rng.uniform(0.1, a.max_occlude_fract))
                w = int((xs.max() - xs.min() + 1) * rng.uniform(0.1, a.max_occlude_fract))
                y0 = int(rng.integers(ys.min(), ys.max() + 1))
                x0 = int(rng.integers(xs.min(), xs.max() + 1))
                mask = mask.copy()
                mask[y0 : y0 + h, x0 : x0 + w] = False
        if a.color_jitter > 0:
            rgb = jitter_colors(rgb, a.color_jitter, rng)
        if a.p_depth_noise > 0 and rng.random() < a.p_depth_noise:
            depth_m = apply_depth_noise(depth_m, a.depth_noise, rng, rgb=rgb)
        return rgb, depth_m, mask

    def _observe(self, crop: Crop, rng: np.random.Generator, augment: bool):
        obj = self.objects[crop.obj_id]
        if augment:
            rgb, depth_m, mask = self._augmented_inputs(crop, rng)
        else:
            rgb, mask = crop.rgb, crop.mask_visib
            depth_m = crop.depth_m()
        return preprocess_crop(
            rgb,
            depth_m,
            1000.0,
            mask,
            crop.K,
            obj.diameter_m,
            self.n_obs,
            crop_offset_xy=crop.offset_xy,
            seed=int(rng.integers(2**31)),
            min_valid_points=self.min_valid_points,
        )

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        crop = self.crops[index]
        obj = self.objects[crop.obj_id]
        rng = np.random.default_rng([self.seed, self.epoch, index])
        try:
            obs = self._observe(crop, rng, augment=True)
        except PreprocessError:  # augmentation removed too much: fall back to the clean crop
            obs = self._observe(crop, rng, augment=False)
        R = crop.R.astype(np.float64)
        t_norm = normalise_translation(crop.t_m, obs.centre_m, obs.scale_m)
        points = obs.points_norm.astype(np.float64)
        if self.augment.rotate_deg > 0:
            axis = rng.normal(size=3)
            angle = np.deg2rad(rng.uniform(0, self.augment.rotate_deg))
            R_p = axis_angle_to_matrix(axis / np.linalg.norm(axis) * angle)
            points, R, t_norm = points @ R_p.T, R_p @ R, R_p @ t_norm
        R_sym, t_sym = self.syms[crop.obj_id]
        f32 = lambda a: torch.as_tensor(np.asarray(a, np.float32))  # noqa: E731
        return {
            "points_obs": f32(points),
            "colors_obs": f32(obs.colors),
            "points_model": f32(self.model_norm[crop.obj_id]),
            "colors_model": f32(obj.colors),
            "R_gt": f32(R),
            "t_gt_norm": f32(t_norm),
            "centre_m": torch.as_tensor(obs.centre_m),
            "scale_m": torch.tensor(obs.scale_m, dtype=torch.float64),
            "sym_continuous": torch.tensor(obj.continuous),
            "R_sym": f32(R_sym),
            "t_sym_norm": f32(t_sym),
            "obj_id": torch.tensor(crop.obj_id),
            "index": torch.tensor(index),
        }
