import numpy as np

from synth.noise import DepthNoise, apply_depth_noise, axial_sigma_m, depth_edges, jitter_colors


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
