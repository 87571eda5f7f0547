"""The renderer's camera model: rendered depth of a known plane equals the analytic depth."""

import numpy as np
import pybullet as p
import pybullet_data
import pytest

from dclpose.synth.render import Light, PinholeCamera, look_at, render


@pytest.fixture(scope="module")
def plane_client():
    c = p.connect(p.DIRECT)
    p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
    p.loadURDF("plane.urdf", physicsClientId=c)
    yield c
    p.disconnect(c)


@pytest.mark.parametrize("size", [(320, 240), (200, 150), (97, 131)])
def test_rendered_plane_depth_matches_the_pinhole_model(plane_client, size):
    W, H = size
    eye = np.array([0.5, 0.3, 0.6])
    R, _ = look_at(eye, [0.0, 0.0, 0.0])
    roll = 0.7  # a rolled camera makes both cx and cy matter
    R = np.array([[np.cos(roll), -np.sin(roll), 0], [np.sin(roll), np.cos(roll), 0], [0, 0, 1]]) @ R
    cam = PinholeCamera(W, H, 43.6, R, -R @ eye)
    _, depth_m, _ = render(cam, Light(shadow=False), plane_client)
    K = cam.K
    v, u = np.mgrid[0:H, 0:W]
    rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((H, W))], -1)
    rays_world = rays_cam @ R  # R^T r, row-wise
    depth_true = -eye[2] / rays_world[..., 2]  # where each ray meets z = 0 (ray has unit camera z)
    hit = depth_m > 0
    assert hit.mean() > 0.5
    err = np.abs(depth_m - depth_true)[hit]
    assert err.mean() < 2e-5 and err.max() < 5e-4  # metres


def test_look_at_puts_the_target_on_the_optical_axis():
    eye, target = np.array([0.3, -0.4, 0.5]), np.array([0.01, 0.02, 0.0])
    R, t = look_at(eye, target)
    p_cam = R @ target + t
    np.testing.assert_allclose(p_cam[:2], 0, atol=1e-12)
    assert p_cam[2] == pytest.approx(np.linalg.norm(target - eye))
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
