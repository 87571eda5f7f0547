"""synth.masks: each segmenter error does what it says, and bleed_fraction measures it."""

from dataclasses import replace

import numpy as np
import pytest

from dclpose.synth.masks import (
    MaskNoise,
    attach_blob,
    attach_neighbour_blob,
    bleed_fraction,
    corrupt_mask,
    dilate,
    erode,
    punch_holes,
    side_bleed,
)

ONLY = MaskNoise.off()


def _square(H=64, W=64, y0=20, y1=44, x0=20, x1=44) -> np.ndarray:
    m = np.zeros((H, W), bool)
    m[y0:y1, x0:x1] = True
    return m


def _disc(H=80, W=80, c=(40, 40), r=15) -> np.ndarray:
    yy, xx = np.mgrid[0:H, 0:W]
    return (yy - c[0]) ** 2 + (xx - c[1]) ** 2 <= r * r


def _extent(m: np.ndarray) -> tuple[int, int, int, int]:
    ys, xs = np.nonzero(m)
    return int(ys.min()), int(ys.max()), int(xs.min()), int(xs.max())


def test_erosion_shrinks_inside_the_mask():
    m = _square()
    e = erode(m, 3)
    assert not (e & ~m).any() and e.sum() < m.sum()
    assert _extent(e) == (23, 40, 23, 40)  # 3 px off every side of rows/cols 20..43


@pytest.mark.parametrize("r", [1, 3, 8])
def test_dilation_grows_by_the_radius_all_round(r):
    m = _square()
    d = dilate(m, r)
    assert not (m & ~d).any()
    assert _extent(d) == (20 - r, 43 + r, 20 - r, 43 + r)
    # every added pixel is within r (and no pixel within r - 1 is missing) of the square
    yy, xx = np.mgrid[0:64, 0:64]
    dist = np.hypot(np.clip(np.maximum(20 - yy, yy - 43), 0, None), np.clip(np.maximum(20 - xx, xx - 43), 0, None))
    assert (dist[d] <= r + 0.5).all() and d[dist <= r - 1].all()


@pytest.mark.parametrize("angle, grows", [(0.0, "right"), (np.pi / 2, "down"), (np.pi, "left"), (-np.pi / 2, "up")])
def test_side_bleed_grows_only_towards_its_direction(angle, grows):
    m = _square()
    out = side_bleed(m, 6, angle)
    y0, y1, x0, x1 = _extent(out)
    expect = {"right": (20, 43, 20, 49), "down": (20, 49, 20, 43), "left": (20, 43, 14, 43), "up": (14, 43, 20, 43)}
    assert (y0, y1, x0, x1) == expect[grows]
    assert not (m & ~out).any()
    assert out.sum() == m.sum() + 6 * 24


def test_side_bleed_diagonal_stays_on_one_side():
    m = _square()
    out = side_bleed(m, 5, np.pi / 4)  # towards +x, +y
    added = out & ~m
    ys, xs = np.nonzero(added)
    assert len(xs) and ((xs > 43) | (ys > 43)).all()


def test_holes_remove_pixels_only():
    m = _disc()
    out = punch_holes(m, 3, 3, np.random.default_rng(0))
    assert not (out & ~m).any() and out.sum() < m.sum()


def test_allowed_restricts_every_kind_of_bleed():
    m = _square()
    allowed = np.zeros_like(m)
    allowed[:, 44:] = True  # only the right of the square may be bled onto
    noise = replace(ONLY, p_dilate=1.0, p_side_bleed=1.0, p_blob=1.0, max_bleed_px=8)
    for seed in range(20):
        out = corrupt_mask(m, noise, np.random.default_rng(seed), allowed=allowed)
        assert not (out & ~m & ~allowed).any()
        assert (out & ~m).any()  # the dilation always reaches the allowed side


def test_neighbour_blob_stays_on_the_touching_neighbour():
    m = _square()
    nb = np.zeros_like(m)
    nb[20:44, 44:60] = True  # touches the square's right side
    far = np.zeros_like(m)
    far[0:8, 0:8] = True
    rng = np.random.default_rng(3)
    out = attach_neighbour_blob(m, nb, 10, rng)
    assert (out & ~m).any() and not (out & ~m & ~nb).any()
    assert np.array_equal(attach_neighbour_blob(m, far, 10, rng), m)  # no contact: unchanged
    noise = replace(ONLY, p_neighbour=1.0, max_bleed_px=6)
    for seed in range(10):
        got = corrupt_mask(m, noise, np.random.default_rng(seed), neighbours=[far, nb])
        assert (got & ~m).any() and not (got & ~m & ~nb).any()


def test_neighbours_none_draws_nothing_for_them():
    """The trainer calls corrupt_mask without neighbours: p_neighbour must not change its stream."""
    m = _disc()
    a = corrupt_mask(m, MaskNoise(), np.random.default_rng(5))
    b = corrupt_mask(m, replace(MaskNoise(), p_neighbour=0.0), np.random.default_rng(5))
    c = corrupt_mask(m, replace(MaskNoise(), p_neighbour=1.0), np.random.default_rng(5))
    assert np.array_equal(a, b) and np.array_equal(a, c)


def test_blob_of_the_surroundings_touches_the_mask():
    m = _disc()
    out = attach_blob(m, 6, np.random.default_rng(1))
    added = out & ~m
    assert added.any() and (dilate(m, 1) & added).any()


def test_never_empty_and_input_not_modified():
    tiny = np.zeros((32, 32), bool)
    tiny[10:12, 10:12] = True  # erosion and holes would wipe it out
    noise = replace(ONLY, p_erode=1.0, max_erode_px=3, p_holes=1.0, max_hole_px=3)
    for seed in range(10):
        before = tiny.copy()
        out = corrupt_mask(tiny, noise, np.random.default_rng(seed))
        assert out.any() and np.array_equal(tiny, before)
    m = _disc()
    before = m.copy()
    for seed in range(10):
        corrupt_mask(m, MaskNoise.segmenter(), np.random.default_rng(seed), allowed=np.ones_like(m), neighbours=[~m])
    assert np.array_equal(m, before)
    empty = np.zeros((8, 8), bool)
    assert not corrupt_mask(empty, MaskNoise(), np.random.default_rng(0)).any()


def test_bleed_fraction_on_a_hand_made_case():
    true = np.zeros((10, 10), bool)
    true[2:6, 2:6] = True  # 16 px
    given = np.zeros_like(true)
    given[2:6, 3:8] = True  # 20 px: 12 on the object, 8 off it
    assert bleed_fraction(given, true) == pytest.approx(8 / 20)
    assert bleed_fraction(true, true) == 0.0
    assert bleed_fraction(np.zeros_like(true), true) == 0.0
    assert bleed_fraction(given & true, true) == 0.0  # a missed part is not bleed


def test_segmenter_preset_bleeds_a_few_percent_on_a_mid_sized_object():
    m = _disc(H=160, W=160, c=(80, 80), r=35)  # ~ a demo object at 640 x 480
    fr = [
        bleed_fraction(corrupt_mask(m, MaskNoise.segmenter(), np.random.default_rng(s), allowed=np.ones_like(m)), m)
        for s in range(200)
    ]
    assert 0.02 < np.mean(fr) < 0.12
    assert max(fr) < 0.5


def test_invalid_settings_are_rejected():
    with pytest.raises(ValueError):
        MaskNoise(p_neighbour=1.5)
    with pytest.raises(ValueError):
        MaskNoise(max_dilate_px=-1)
    with pytest.raises(ValueError):
        corrupt_mask(np.zeros((2, 2, 2), bool), MaskNoise(), np.random.default_rng(0))
