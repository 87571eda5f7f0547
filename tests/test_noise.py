from dataclasses import replace

import numpy as np
import pytest

from dclpose.synth.noise import DepthNoise, apply_depth_noise, axial_sigma_m, depth_edges, jitter_colors


def test_axial_noise_grows_with_distance_and_has_the_model_sigma():
    rng = np.random.default_rng(0)
    noise = DepthNoise(edge_dropout=0.0, random_dropout=0.0)
    for z in (0.5, 1.2):
        depth = np.full((200, 200), z)
        noisy = apply_depth_noise(depth, noise, rng)
        assert abs((noisy - depth).std() - axial_sigma_m(z, noise)) < 0.05 * axial_sigma_m(z, noise)
    assert axial_sigma_m(1.2, noise) > axial_sigma_m(0.5, noise)


def test_dropouts_hit_edges_and_keep_missing_pixels_missing():
    rng = np.random.default_rng(1)
    depth = np.full((64, 64), 0.6)
    depth[:, 32:] = 0.9
    depth[:4] = 0.0
    edges = depth_edges(depth, 0.02)
    assert edges[10:, 31:33].all() and not edges[10:, :28].any()
    noisy = apply_depth_noise(depth, DepthNoise(edge_dropout=1.0, random_dropout=0.0), rng)
    assert (noisy[10:, 31:33] == 0).all() and (noisy[:4] == 0).all() and (noisy[10:, 10] > 0).all()


def test_color_jitter_changes_colours_within_uint8():
    rng = np.random.default_rng(2)
    rgb = np.full((8, 8, 3), 120, np.uint8)
    out = jitter_colors(rgb, 0.3, rng)
    assert out.dtype == np.uint8 and not np.array_equal(out, rgb)
    assert np.array_equal(jitter_colors(rgb, 0.0, rng), rgb)


QUIET = DepthNoise(sigma_base_m=0.0, sigma_quad_m=0.0, edge_dropout=0.0, random_dropout=0.0)


def test_lateral_jitter_moves_edges_by_about_sigma_and_keeps_flat_regions():
    from dclpose.synth.noise import lateral_jitter

    rng = np.random.default_rng(3)
    sigma = 1.5
    depth = np.full((400, 100), 0.6)
    depth[:, 50:] = 0.9  # a vertical step edge between columns 49 and 50
    out = lateral_jitter(depth, sigma, rng)
    wrong = out != depth
    assert not wrong[:, :40].any() and not wrong[:, 60:].any()  # > 6 sigma from the edge: untouched
    # a pixel reads the other side when its x offset crosses the edge: E|rint(N(0, sigma))| per row
    per_row = wrong.sum(axis=1).mean()
    expect = np.abs(np.rint(np.random.default_rng(0).normal(0, sigma, 1_000_000))).mean()
    assert per_row == pytest.approx(expect, rel=0.1)
    assert 0.6 * sigma < per_row < 1.0 * sigma
    through = apply_depth_noise(depth, replace(QUIET, lateral_jitter_px=sigma), np.random.default_rng(3))
    assert (through[:, :40] == 0.6).all() and (through[:, 60:] == 0.9).all()


def test_quantisation_steps_grow_with_z_squared():
    step = 0.0017
    z = np.linspace(0.4, 1.6, 200_000)[None, :]
    out = apply_depth_noise(z, replace(QUIET, disparity_step_m2=step), np.random.default_rng(0))[0]
    assert np.all(np.diff(out) >= 0)  # monotonic: a staircase, not a sawtooth
    levels = np.unique(out)
    gaps = np.diff(levels)
    mid = (levels[1:] + levels[:-1]) / 2
    np.testing.assert_allclose(gaps, step * mid**2, rtol=0.01)
    assert np.abs(out - z[0]).max() <= 0.5 * step * 1.6**2 * 1.01  # never off by more than half a step
    near, far = gaps[mid < 0.6].mean(), gaps[mid > 1.4].mean()
    assert far / near > (1.4 / 0.6) ** 2 * 0.95


def test_dark_and_specular_holes_only_where_rgb_is_dark_or_bright():
    depth = np.full((60, 90), 0.7)
    rgb = np.full((60, 90, 3), 128, np.uint8)
    rgb[10:20, 10:30] = 5  # dark
    rgb[30:45, 50:80] = 255  # saturated
    noise = replace(QUIET, dark_below=25, bright_above=250, dark_dropout=1.0)
    out = apply_depth_noise(depth, noise, np.random.default_rng(4), rgb=rgb)
    spots = np.zeros(depth.shape, bool)
    spots[10:20, 10:30] = spots[30:45, 50:80] = True
    assert (out[spots] == 0).all() and (out[~spots] == 0.7).all()
    assert (apply_depth_noise(depth, noise, np.random.default_rng(4)) == 0.7).all()  # no rgb: no such holes
    half = apply_depth_noise(depth, replace(noise, dark_dropout=0.5), np.random.default_rng(4), rgb=rgb)
    assert 0.45 < (half[spots] == 0).mean() < 0.55 and (half[~spots] == 0.7).all()


def test_dark_holes_come_in_patches_not_salt_and_pepper():
    from dclpose.synth.noise import patchy_subset

    region = np.zeros((240, 320), bool)
    region[20:220, 40:300] = True
    holes = patchy_subset(region, 0.4, np.random.default_rng(6))
    assert not (holes & ~region).any()
    assert (holes[region]).mean() == pytest.approx(0.4, abs=0.01)
    inner = holes[1:-1, 1:-1]
    all4 = inner & holes[:-2, 1:-1] & holes[2:, 1:-1] & holes[1:-1, :-2] & holes[1:-1, 2:]
    assert all4.sum() / inner.sum() > 0.7  # independent pixels would give 0.4^4 = 0.03


def test_sensor_preset_adds_every_effect_and_keeps_missing_pixels_missing():
    rng = np.random.default_rng(5)
    depth = np.full((120, 160), 0.8)
    depth[40:80, 60:100] = 0.5
    depth[:5] = 0.0
    rgb = np.full((120, 160, 3), 120, np.uint8)
    rgb[90:100, 10:20] = 0
    out = apply_depth_noise(depth, DepthNoise.sensor(), rng, rgb=rgb)
    assert (out[:4] == 0).all()
    assert (out[90:100, 10:20] == 0).mean() > 0.3
    flat = out[20:30, 20:40]
    assert 0.0005 < flat[flat > 0].std() < 0.01
