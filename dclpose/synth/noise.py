"""Sensor realism for rendered frames: depth noise and colour jitter (numpy only).

Used by the generator (`--depth-noise`, `--color-jitter`) and reusable as training
augmentation, since both take and return plain arrays.

The axial noise follows the structured-light model of Nguyen, Izadi and Lovell (3DIMPVT 2012):
sigma_z(z) = 1.2 mm + 1.9 mm * (z - 0.4 m)^2 / m^2, growing with distance; dropouts hit pixels on
depth discontinuities, where real sensors lose the return. The `DepthNoise.sensor()` preset adds
what a real RGB-D camera also does: lateral jitter (each pixel reads a neighbour's depth, up to
~1 px, so edges wobble), holes on dark or specular spots (low or saturated intensity in the RGB,
lost in patches), small dropout blobs, and disparity quantisation (1/z on a lattice, so the
steps grow with z^2, as a stereo or structured-light sensor's).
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
        lateral_jitter_px: standard deviation of the (rounded) offset each pixel reads its depth
            from, px; 0 = off.
        dark_below, bright_above: a pixel whose rgb mean is below / at or above these (0-255) is a
            dark / specular spot (0 and 256 = off; needs the rgb);
        dark_dropout: fraction of the dark or specular pixels that read 0, lost in patches of
            ~8 px (a real sensor loses a dark surface in clusters, not as salt and pepper).
        blob_dropouts: up to this many elliptic holes per frame (uniform 0..n), axes up to
            max_blob_px.
        disparity_step_m2: quantisation of 1/z in 1/m (steps of disparity_step_m2 * z^2 in depth);
            0 = off.
    """

    sigma_base_m: float = 0.0012
    sigma_quad_m: float = 0.0019
    edge_jump_m: float = 0.02
    edge_dropout: float = 0.5
    random_dropout: float = 0.002
    lateral_jitter_px: float = 0.0
    dark_below: int = 0
    bright_above: int = 256
    dark_dropout: float = 0.5
    blob_dropouts: int = 0
    max_blob_px: int = 6
    disparity_step_m2: float = 0.0

    @staticmethod
    def sensor() -> DepthNoise:
        """A depth camera's noise: axial + lateral jitter, edge/dark/specular holes, blobs, quantisation.

        disparity_step_m2 = z-step / z^2 (1/m), the step of 1/z: 0.0017 gives 0.4 mm steps at
        0.5 m and 2.4 mm at 1.2 m, about a RealSense D415 at 1/8-pixel subpixel resolution.
        """
        return DepthNoise(
            lateral_jitter_px=0.7,
            dark_below=25,
            bright_above=250,
            dark_dropout=0.5,
            blob_dropouts=3,
            max_blob_px=6,
            disparity_step_m2=0.0017,
        )


def axial_sigma_m(z_m: np.ndarray, noise: DepthNoise) -> np.ndarray:
    """Returns the axial noise standard deviation in metres at depth z_m."""
    return noise.sigma_base_m + noise.sigma_quad_m * (np.asarray(z_m) - 0.4) ** 2


def depth_edges(depth_m: np.ndarray, jump_m: float) -> np.ndarray:
    """Returns an (H, W) bool map of pixels next to a depth jump larger than jump_m."""
    d = depth_m.astype(np.float32)
    grad = np.maximum(np.abs(cv2.Sobel(d, cv2.CV_32F, 1, 0, ksize=1)), np.abs(cv2.Sobel(d, cv2.CV_32F, 0, 1, ksize=1)))
    edges = grad > jump_m
    return cv2.dilate(edges.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)


def lateral_jitter(depth_m: np.ndarray, sigma_px: float, rng: np.random.Generator) -> np.ndarray:
    """Each pixel reads the depth of a pixel displaced by a rounded N(0, sigma_px) offset (edges wobble)."""
    if sigma_px <= 0:
        return depth_m.copy()
    H, W = depth_m.shape
    dy = np.rint(rng.normal(0.0, sigma_px, (H, W))).astype(np.int64)
    dx = np.rint(rng.normal(0.0, sigma_px, (H, W))).astype(np.int64)
    yy = np.clip(np.arange(H)[:, None] + dy, 0, H - 1)
    xx = np.clip(np.arange(W)[None, :] + dx, 0, W - 1)
    return depth_m[yy, xx]


def patchy_subset(region: np.ndarray, fraction: float, rng: np.random.Generator, cell_px: int = 8) -> np.ndarray:
    """Returns about `fraction` of the region's pixels, in smooth patches of ~cell_px.

    A Gaussian field drawn on a cell_px grid and upsampled bilinearly is thresholded at its
    `fraction` quantile over the region, so the share is exact and the holes are clustered.
    """
    region = np.asarray(region, bool)
    if fraction <= 0 or not region.any():
        return np.zeros(region.shape, bool)
    if fraction >= 1:
        return region.copy()
    H, W = region.shape
    coarse = rng.normal(size=(H // cell_px + 2, W // cell_px + 2)).astype(np.float32)
    field = cv2.resize(coarse, (W + 2 * cell_px, H + 2 * cell_px), interpolation=cv2.INTER_LINEAR)
    ox, oy = int(rng.integers(cell_px)), int(rng.integers(cell_px))
    field = field[oy : oy + H, ox : ox + W]
    return region & (field < np.quantile(field[region], fraction))


def quantise_disparity(depth_m: np.ndarray, step_per_m: float) -> np.ndarray:
    """Rounds depth to the levels of a disparity sensor: 1/z on a lattice of step_per_m (1/m).

    The levels z_k = 1 / (k step) are a fixed set, so the spacing grows as step * z^2 (0.4 mm at
    0.5 m and 2.4 mm at 1.2 m for step 0.0017 /m); 0 (no measurement) stays 0.
    """
    z = np.asarray(depth_m, np.float64)
    out = np.zeros_like(z)
    ok = z > 0
    k = np.maximum(np.round(1.0 / (z[ok] * step_per_m)), 1.0)
    out[ok] = 1.0 / (k * step_per_m)
    return out


def _blob_holes(shape: tuple[int, int], n: int, max_px: int, rng: np.random.Generator) -> np.ndarray:
    holes = np.zeros(shape, np.uint8)
    for _ in range(n):
        c = (int(rng.integers(shape[1])), int(rng.integers(shape[0])))
        axes = (int(rng.integers(1, max_px + 1)), int(rng.integers(1, max_px + 1)))
        cv2.ellipse(holes, c, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    return holes.astype(bool)


def apply_depth_noise(
    depth_m: np.ndarray, noise: DepthNoise, rng: np.random.Generator, rgb: np.ndarray | None = None
) -> np.ndarray:
    """Returns a noisy copy of depth_m (metres, 0 = missing).

    Axial noise, edge and random dropouts; with the sensor settings also lateral jitter, holes where
    rgb (uint8, same H x W, optional) is dark or saturated, dropout blobs and disparity quantisation.
    """
    depth_m = np.asarray(depth_m, np.float64)
    if noise.lateral_jitter_px > 0:
        depth_m = lateral_jitter(depth_m, noise.lateral_jitter_px, rng)
    valid = depth_m > 0
    out = depth_m + rng.normal(size=depth_m.shape) * axial_sigma_m(depth_m, noise)
    if noise.disparity_step_m2 > 0:
        out = quantise_disparity(out, noise.disparity_step_m2)
    drop = depth_edges(depth_m, noise.edge_jump_m) & (rng.random(depth_m.shape) < noise.edge_dropout)
    drop |= rng.random(depth_m.shape) < noise.random_dropout
    if rgb is not None and (noise.dark_below > 0 or noise.bright_above < 256):
        grey = np.asarray(rgb, np.float32).mean(axis=-1)
        spots = (grey < noise.dark_below) | (grey >= noise.bright_above)
        drop |= patchy_subset(spots, noise.dark_dropout, rng)
    if noise.blob_dropouts > 0 and noise.max_blob_px > 0:
        drop |= _blob_holes(depth_m.shape, int(rng.integers(0, noise.blob_dropouts + 1)), noise.max_blob_px, rng)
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
