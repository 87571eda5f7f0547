"""Sensor realism for rendered frames: depth noise and colour jitter (numpy only).

Used by the generator (`--depth-noise`, `--color-jitter`) and reusable as training
augmentation, since both take and return plain arrays.

The axial noise follows the structured-light model of Nguyen, Izadi and Lovell (3DIMPVT 2012):
sigma_z(z) = 1.2 mm + 1.9 mm * (z - 0.4 m)^2 / m^2, growing with distance; dropouts hit pixels on
depth discontinuities, where real sensors lose the return.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class DepthNoise:
    """Depth noise settings.

    Attributes:
        sigma_base_m: axial standard deviation at 0.4 m, metres.
        sigma_quad_m: growth of the standard deviation per (z - 0.4 m)^2, metres per m^2.
        edge_jump_m: a depth step larger than this between neighbours marks an edge.
        edge_dropout: probability that an edge pixel reads 0 (no measurement).
        random_dropout: probability that any pixel reads 0.
    """

    sigma_base_m: float = 0.0012
    sigma_quad_m: float = 0.0019
    edge_jump_m: float = 0.02
    edge_dropout: float = 0.5
    random_dropout: float = 0.002


def axial_sigma_m(z_m: np.ndarray, noise: DepthNoise) -> np.ndarray:
    """Returns the axial noise standard deviation in metres at depth z_m."""
    return noise.sigma_base_m + noise.sigma_quad_m * (np.asarray(z_m) - 0.4) ** 2


def depth_edges(depth_m: np.ndarray, jump_m: float) -> np.ndarray:
    """Returns an (H, W) bool map of pixels next to a depth jump larger than jump_m."""
    d = depth_m.astype(np.float32)
    grad = np.maximum(np.abs(cv2.Sobel(d, cv2.CV_32F, 1, 0, ksize=1)), np.abs(cv2.Sobel(d, cv2.CV_32F, 0, 1, ksize=1)))
    edges = grad > jump_m
    return cv2.dilate(edges.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)


def apply_depth_noise(depth_m: np.ndarray, noise: DepthNoise, rng: np.random.Generator) -> np.ndarray:
    """Returns a noisy copy of depth_m (metres, 0 = missing): axial noise, edge and random dropouts."""
    valid = depth_m > 0
    out = depth_m + rng.normal(size=depth_m.shape) * axial_sigma_m(depth_m, noise)
    drop = depth_edges(depth_m, noise.edge_jump_m) & (rng.random(depth_m.shape) < noise.edge_dropout)
    drop |= rng.random(depth_m.shape) < noise.random_dropout
    out[drop | ~valid] = 0.0
    return np.maximum(out, 0.0)


def jitter_colors(rgb: np.ndarray, strength: float, rng: np.random.Generator) -> np.ndarray:
    """Returns rgb (uint8) with random brightness, contrast and per-channel tint of the given strength."""
    img = rgb.astype(np.float32)
    brightness = 1.0 + rng.uniform(-strength, strength)
    contrast = 1.0 + rng.uniform(-strength, strength)
    tint = 1.0 + rng.uniform(-strength / 2, strength / 2, size=3)
    mean = img.mean()
    img = ((img - mean) * contrast + mean) * brightness * tint
    return np.clip(np.round(img), 0, 255).astype(np.uint8)
