import numpy as np
import pytest

from dclpose.core.preprocess import (
    PreprocessError,
    denormalise_translation,
    normalise_translation,
    preprocess_crop,
)

K = np.array([[600.0, 0.0, 63.5], [0.0, 600.0, 63.5], [0.0, 0.0, 1.0]])
DIAMETER_M = 0.1


def crop(h=128, w=128, z_m=0.7, scale_mm=0.1):
    """A flat square target 48 px wide at z_m, in raw uint16 units of scale_mm."""
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[..., 0] = 200
    depth = np.full((h, w), round(z_m * 1000 / scale_mm), np.uint16)
    mask = np.zeros((h, w), bool)
    mask[40:88, 40:88] = True
    return rgb, depth, mask


def run(rgb, depth, mask, **kw):
    args = dict(depth_scale_mm=0.1, K=K, diameter_m=DIAMETER_M, n_points=256)
    args.update(kw)
    return preprocess_crop(rgb, depth, mask=mask, **args)


def test_outputs_are_the_network_inputs_with_the_normalisation_it_applied():
    rgb, depth, mask = crop()
    obs = run(rgb, depth, mask)
    assert obs.points_norm.shape == (256, 3) and obs.points_norm.dtype == np.float32
    assert obs.colors.shape == (256, 3) and np.allclose(obs.colors[:, 0], 200 / 255)
    assert obs.n_valid == 48 * 48 and obs.warnings == ()
    np.testing.assert_allclose(obs.points_norm.mean(0), 0, atol=1e-6)
    np.testing.assert_allclose(obs.centre_m[2], 0.7, atol=1e-9)
    np.testing.assert_allclose(obs.points_cam_m[:, 2], 0.7, atol=1e-7)
    # a 48 px square at 0.7 m and f = 600 px spans 47/600*0.7 m between pixel centres
    span_m = obs.points_cam_m[:, 0].max() - obs.points_cam_m[:, 0].min()
    assert span_m <= 47 / 600 * 0.7 + 1e-9


def test_same_seed_same_output_other_seed_other_sample():
    rgb, depth, mask = crop()
    a, b, c = run(rgb, depth, mask, seed=3), run(rgb, depth, mask, seed=3), run(rgb, depth, mask, seed=4)
    np.testing.assert_array_equal(a.points_norm, b.points_norm)
    assert not np.array_equal(a.pixels_vu, c.pixels_vu)


def test_crop_offset_gives_the_same_points_as_the_full_image():
    rgb, depth, mask = crop(h=480, w=640)
    K_full = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
    full = run(rgb, depth, mask, K=K_full, n_points=48 * 48)
    sub = run(
        rgb[30:100, 20:110],
        depth[30:100, 20:110],
        mask[30:100, 20:110],
        K=K_full,
        crop_offset_xy=(20, 30),
        n_points=48 * 48,
    )
    np.testing.assert_allclose(np.sort(full.points_cam_m, 0), np.sort(sub.points_cam_m, 0), atol=1e-9)


def test_translation_normalisation_round_trip():
    t = np.array([0.1, -0.2, 0.9])
    centre = np.array([0.12, -0.19, 0.88])
    np.testing.assert_allclose(denormalise_translation(normalise_translation(t, centre, 0.2), centre, 0.2), t)


def test_few_points_are_resampled_with_a_warning():
    rgb, depth, mask = crop()
    small = np.zeros_like(mask)
    small[50:58, 50:58] = True  # 64 valid pixels < 256
    obs = run(rgb, depth, small)
    assert obs.n_valid == 64 and len(obs.points_norm) == 256
    assert any("resampled" in w for w in obs.warnings)


def test_background_leaking_through_the_mask_is_dropped():
    rgb, depth, mask = crop()
    depth[40:44, 40:88] = 20000  # 2 m behind the target, 4 of 48 rows
    obs = run(rgb, depth, mask)
    assert obs.n_valid == 44 * 48
    np.testing.assert_allclose(obs.points_cam_m[:, 2], 0.7, atol=1e-7)


def test_float_depth_in_metres():
    rgb, depth, mask = crop()
    obs = run(rgb, depth.astype(np.float32) * 1e-4, mask, depth_scale_mm=1000.0)
    np.testing.assert_allclose(obs.centre_m[2], 0.7, atol=1e-6)


@pytest.mark.parametrize(
    "mutate, kind",
    [
        (lambda r, d, m: (r, d, np.zeros_like(m)), "empty_mask"),
        (lambda r, d, m: (r, np.zeros_like(d), m), "too_few_points"),
        (lambda r, d, m: (r[:-1], d, m), "shape_mismatch"),
        (lambda r, d, m: (r, d, m[:, :-1]), "shape_mismatch"),
        (lambda r, d, m: (r, d.astype(np.uint8), m), "bad_dtype"),
        (lambda r, d, m: (r.astype(np.float32), d, m), "bad_dtype"),
        (lambda r, d, m: (r, np.where(m, np.nan, d * 1e-4).astype(np.float32), m), "invalid_depth"),
        (lambda r, d, m: (r, np.full(d.shape, np.inf, np.float32), m), "invalid_depth"),
        (lambda r, d, m: (r, -d.astype(np.float32), m), "invalid_depth"),
        (lambda r, d, m: (r[:0], d[:0], m[:0]), "empty_crop"),
    ],
)
def test_bad_inputs_raise_clear_errors(mutate, kind):
    rgb, depth, mask = mutate(*crop())
    with pytest.raises(PreprocessError) as err:
        run(rgb, depth, mask, depth_scale_mm=0.1 if depth.dtype == np.uint16 else 1000.0)
    assert err.value.kind == kind


@pytest.mark.parametrize("K_bad", [np.full((3, 3), np.nan), -np.eye(3), np.eye(4)])
def test_bad_intrinsics(K_bad):
    with pytest.raises(PreprocessError) as err:
        run(*crop(), K=K_bad)
    assert err.value.kind == "invalid_intrinsics"


@pytest.mark.parametrize("kw", [dict(depth_scale_mm=0.0), dict(depth_scale_mm=np.nan)])
def test_bad_depth_scale(kw):
    with pytest.raises(PreprocessError) as err:
        run(*crop(), **kw)
    assert err.value.kind == "bad_depth_scale"
