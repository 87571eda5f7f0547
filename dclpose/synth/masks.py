"""Segmentation-mask corruption: the masks a real segmenter (Mask R-CNN, SAM, CNOS, ...) gives.

Used by the generator for the `test_masks` split and by the trainer as augmentation, so the two
draw from the same model of what goes wrong. Every function takes and returns an (H, W) bool
mask and never changes its input.

What a segmenter gets wrong, each drawn per mask with its own amount in pixels:
- **erosion**: the mask stops short of the object's silhouette (0..max_erode_px);
- **dilation all round**: the mask bleeds onto whatever surrounds the object (1..max_bleed_px);
- **bleed on one side**: the mask is smeared towards one direction, as a boundary that is off by
  a few pixels on the side with weak image edges;
- **neighbour bleed**: a blob of a touching region (a neighbouring object or the table) attached
  to the mask; given the frame's other objects (`neighbours`), a blob of a touching object's
  own pixels, the way a segmenter merges two objects that meet;
- **holes**: small discs missing inside the mask (specular or dark spots).

`bleed_fraction(corrupt, true)` measures the result the way the issue's tables do: the fraction
of mask pixels that are not on the object.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class MaskNoise:
    """How masks are corrupted (lengths in pixels, probabilities in [0, 1]).

    Attributes:
        p_erode: probability of eroding the mask first.
        max_erode_px: largest erosion radius.
        p_dilate: probability of dilating all round.
        max_dilate_px: largest all-round dilation radius; None: max_bleed_px.
        p_side_bleed: probability of smearing the mask towards one direction.
        p_blob: probability of attaching a blob of the surroundings (neighbour bleed).
        max_bleed_px: largest dilation (unless max_dilate_px) / smear / blob radius.
        p_holes: probability of punching holes.
        max_holes: largest number of holes.
        max_hole_px: largest hole radius.
        p_neighbour: probability of attaching a blob of a touching neighbour's pixels (radius up
            to 2 * max_bleed_px, restricted to that neighbour); only drawn when corrupt_mask is
            given `neighbours`, so callers without them get the same random stream as before.
    """

    p_erode: float = 0.5
    max_erode_px: int = 3
    p_dilate: float = 0.5
    p_side_bleed: float = 0.5
    p_blob: float = 0.3
    max_bleed_px: int = 8
    p_holes: float = 0.2
    max_holes: int = 3
    max_hole_px: int = 3
    p_neighbour: float = 0.3
    max_dilate_px: int | None = None

    def __post_init__(self) -> None:
        for name in ("p_erode", "p_dilate", "p_side_bleed", "p_blob", "p_holes", "p_neighbour"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"MaskNoise.{name} must be in [0, 1], got {p}")
        for name in ("max_erode_px", "max_bleed_px", "max_holes", "max_hole_px", "max_dilate_px"):
            if getattr(self, name) is not None and getattr(self, name) < 0:
                raise ValueError(f"MaskNoise.{name} must be >= 0, got {getattr(self, name)}")

    @staticmethod
    def segmenter() -> MaskNoise:
        """The test_masks split's model, tuned to the issue's measurement: on the demo test frames
        (640 x 480) about 6 % of a mask's pixels are off the object on average (median ~4 %).

        Every other mask is eroded by 1-3 px and every other one dilated by 1-2 px all round (a
        boundary a little off everywhere); 40 % bleed 1-8 px on one side, 20 % get a blob of the
        surroundings and 30 % a blob of a touching object (radius up to 16 px), 20 % holes.
        MaskNoise() (the trainer's default) dilates up to 8 px and averages about 12 %.
        """
        return MaskNoise(
            p_erode=0.5,
            max_erode_px=3,
            p_dilate=0.5,
            max_dilate_px=2,
            p_side_bleed=0.4,
            p_blob=0.2,
            max_bleed_px=8,
            p_holes=0.2,
            p_neighbour=0.3,
        )

    @staticmethod
    def off() -> MaskNoise:
        return MaskNoise(p_erode=0, p_dilate=0, p_side_bleed=0, p_blob=0, p_holes=0, p_neighbour=0)


def _disc(radius_px: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_px + 1, 2 * radius_px + 1))


def erode(mask: np.ndarray, radius_px: int) -> np.ndarray:
    """The mask shrunk by radius_px (a disc)."""
    if radius_px <= 0:
        return mask.copy()
    return cv2.erode(mask.astype(np.uint8), _disc(radius_px)).astype(bool)


def dilate(mask: np.ndarray, radius_px: int) -> np.ndarray:
    """The mask grown by radius_px all round (a disc)."""
    if radius_px <= 0:
        return mask.copy()
    return cv2.dilate(mask.astype(np.uint8), _disc(radius_px)).astype(bool)


def side_bleed(mask: np.ndarray, length_px: int, angle_rad: float) -> np.ndarray:
    """The mask smeared by up to length_px towards the direction angle_rad (image x right, y down)."""
    out = mask.copy()
    if length_px <= 0:
        return out
    H, W = mask.shape
    dx, dy = np.cos(angle_rad), np.sin(angle_rad)
    for s in range(1, length_px + 1):
        ox, oy = int(round(s * dx)), int(round(s * dy))
        src = mask[max(0, -oy) : H - max(0, oy), max(0, -ox) : W - max(0, ox)]
        out[max(0, oy) : H - max(0, -oy), max(0, ox) : W - max(0, -ox)] |= src
    return out


def _ellipse_at(
    shape: tuple[int, int], xs: np.ndarray, ys: np.ndarray, radius_px: int, rng: np.random.Generator
) -> np.ndarray:
    """A filled random ellipse (axes 1..radius_px, random angle) centred on one of the pixels (xs, ys)."""
    i = int(rng.integers(len(xs)))
    axes = (int(rng.integers(1, radius_px + 1)), int(rng.integers(1, radius_px + 1)))
    blob = np.zeros(shape, np.uint8)
    cv2.ellipse(blob, (int(xs[i]), int(ys[i])), axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    return blob.astype(bool)


def attach_blob(mask: np.ndarray, radius_px: int, rng: np.random.Generator) -> np.ndarray:
    """The mask with an ellipse of the surroundings attached at a random boundary pixel."""
    out = mask.copy()
    boundary = mask & ~erode(mask, 1)
    ys, xs = np.nonzero(boundary)
    if len(xs) == 0 or radius_px <= 0:
        return out
    return out | _ellipse_at(mask.shape, xs, ys, radius_px, rng)


def attach_neighbour_blob(
    mask: np.ndarray, neighbour: np.ndarray, radius_px: int, rng: np.random.Generator
) -> np.ndarray:
    """The mask with an ellipse of `neighbour`'s pixels attached where the two meet.

    The ellipse is centred on a neighbour pixel within 2 px of the mask and keeps only neighbour
    pixels, so the mask grows onto that object and nowhere else. Unchanged if they do not touch.
    """
    out = mask.copy()
    nb = np.asarray(neighbour, bool)
    contact = nb & dilate(mask, 2) & ~mask
    ys, xs = np.nonzero(contact)
    if len(xs) == 0 or radius_px <= 0:
        return out
    return out | (_ellipse_at(mask.shape, xs, ys, radius_px, rng) & nb)


def punch_holes(mask: np.ndarray, n_holes: int, max_radius_px: int, rng: np.random.Generator) -> np.ndarray:
    """The mask with n_holes discs (radius 1..max_radius_px) removed at random mask pixels."""
    out = mask.copy()
    ys, xs = np.nonzero(mask)
    if len(xs) == 0 or max_radius_px <= 0:
        return out
    holes = np.zeros(mask.shape, np.uint8)
    for _ in range(n_holes):
        i = int(rng.integers(len(xs)))
        cv2.circle(holes, (int(xs[i]), int(ys[i])), int(rng.integers(1, max_radius_px + 1)), 1, -1)
    return out & ~holes.astype(bool)


def corrupt_mask(
    mask: np.ndarray,
    noise: MaskNoise,
    rng: np.random.Generator,
    allowed: np.ndarray | None = None,
    neighbours: list[np.ndarray] | None = None,
) -> np.ndarray:
    """Returns a segmenter-like copy of mask (bool (H, W)), each error drawn with its probability.

    allowed: optional (H, W) bool map of pixels the mask may bleed onto (e.g. pixels with valid
    depth); the erosion and holes are never undone by it.
    neighbours: optional (H, W) bool masks of the frame's other objects (their visible pixels);
    with probability p_neighbour a blob of one that touches the mask is attached (see
    attach_neighbour_blob). None (the default) draws nothing for it.
    """
    m = np.asarray(mask, bool)
    if m.ndim != 2:
        raise ValueError(f"mask must be 2-D (H, W), got shape {m.shape}")
    out = m
    if noise.max_erode_px > 0 and rng.random() < noise.p_erode:
        out = erode(out, int(rng.integers(1, noise.max_erode_px + 1)))
    grown = out
    if noise.max_bleed_px > 0:
        if rng.random() < noise.p_dilate:
            max_dilate = noise.max_bleed_px if noise.max_dilate_px is None else noise.max_dilate_px
            grown = dilate(grown, int(rng.integers(1, max_dilate + 1))) if max_dilate > 0 else grown
        if rng.random() < noise.p_side_bleed:
            grown = side_bleed(grown, int(rng.integers(1, noise.max_bleed_px + 1)), float(rng.uniform(0, 2 * np.pi)))
        if rng.random() < noise.p_blob:
            grown = attach_blob(grown, int(rng.integers(2, 2 * noise.max_bleed_px + 1)), rng)
        if neighbours is not None and rng.random() < noise.p_neighbour:
            ring = dilate(m, 2) & ~m
            near = [nb for nb in neighbours if (np.asarray(nb, bool) & ring).any()]
            if near:  # attached where the true outlines meet, so an eroded mask still gets it
                nb = near[int(rng.integers(len(near)))]
                blob = attach_neighbour_blob(m, nb, int(rng.integers(2, 2 * noise.max_bleed_px + 1)), rng) & ~m
                grown = grown | blob
    if allowed is not None:
        grown = out | (grown & np.asarray(allowed, bool))
    if noise.max_holes > 0 and rng.random() < noise.p_holes:
        grown = punch_holes(grown, int(rng.integers(1, noise.max_holes + 1)), noise.max_hole_px, rng)
    if not grown.any():  # never hand back an empty mask for a visible object
        return m.copy()
    return grown


def bleed_fraction(corrupt: np.ndarray, true: np.ndarray) -> float:
    """Fraction of the corrupt mask's pixels that are not on the object (0 for an empty mask)."""
    c = np.asarray(corrupt, bool)
    n = int(c.sum())
    return float((c & ~np.asarray(true, bool)).sum() / n) if n else 0.0
