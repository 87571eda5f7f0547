import numpy as np
import pytest

from dclpose.core.camera import backproject_depth, check_K, crop_K, project_points, transform_points

K = np.array([[600.0, 0.0, 319.5], [0.0, 610.0, 239.5], [0.0, 0.0, 1.0]])


def test_check_K_accepts_9_values_and_rejects_bad_matrices():
    assert check_K(K.reshape(-1)).shape == (3, 3)
    for bad in (
        np.eye(2),
        np.array([[np.nan, 0, 1], [0, 1, 1], [0, 0, 1]]),
        np.array([[-5.0, 0, 1], [0, 5, 1], [0, 0, 1]]),
        np.array([[5.0, 0.1, 1], [0, 5, 1], [0, 0, 1]]),
        np.array([[5.0, 0, 1], [0, 5, 1], [0, 0, 2]]),
    ):
        with pytest.raises(ValueError):
            check_K(bad)


def test_principal_point_pixel_backprojects_onto_the_optical_axis():
    depth = np.zeros((480, 640))
    depth[239, 319] = 0.8  # the pixel nearest the principal point (319.5, 239.5)
    points, vu = backproject_depth(depth, K)
    assert vu.tolist() == [[239, 319]]
    np.testing.assert_allclose(points[0], [-0.5 / 600 * 0.8, -0.5 / 610 * 0.8, 0.8], atol=1e-12)


def test_backproject_then_project_returns_the_pixels_in_full_and_cropped_images():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.4, 1.2, size=(480, 640))
    mask = rng.random((480, 640)) < 0.01
    points, vu = backproject_depth(depth, K, mask)
    uv = project_points(points, K)
    np.testing.assert_allclose(uv, vu[:, ::-1], atol=1e-9)

    x0, y0 = 200, 100  # the same pixels seen through a crop, with the full image's K
    crop_depth, crop_mask = depth[y0 : y0 + 150, x0 : x0 + 220], mask[y0 : y0 + 150, x0 : x0 + 220]
    pts_crop, vu_crop = backproject_depth(crop_depth, K, crop_mask, crop_offset_xy=(x0, y0))
    inside = (vu[:, 0] >= y0) & (vu[:, 0] < y0 + 150) & (vu[:, 1] >= x0) & (vu[:, 1] < x0 + 220)
    np.testing.assert_allclose(np.sort(pts_crop, axis=0), np.sort(points[inside], axis=0), atol=1e-12)
    np.testing.assert_allclose(project_points(pts_crop, crop_K(K, x0, y0)), vu_crop[:, ::-1], atol=1e-9)


def test_points_behind_the_camera_project_to_nan():
    uv = project_points(np.array([[0.0, 0.0, -1.0], [0.1, 0.0, 1.0]]), K)
    assert np.isnan(uv[0]).all() and np.isfinite(uv[1]).all()


def test_transform_points():
    R = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    np.testing.assert_allclose(transform_points(R, [1, 2, 3], np.array([[1.0, 0, 0]])), [[1, 3, 3]])


def test_shape_errors_name_the_shape():
    with pytest.raises(ValueError, match=r"\(5,\)"):
        backproject_depth(np.zeros(5), K)
    with pytest.raises(ValueError, match="mask shape"):
        backproject_depth(np.zeros((4, 4)), K, np.zeros((3, 4), bool))
