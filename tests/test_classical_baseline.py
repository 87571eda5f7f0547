"""bench/classical_baseline.py: the 4 x 4 -> (R, t) frame direction, and FPFH + RANSAC + ICP on a
synthetic cloud with a known pose (that part runs only where open3d imports: the `baseline` extra)."""

import numpy as np
import pytest
from bench_support import load_bench

from dclpose.core.rotations import axis_angle_to_matrix, geodesic_angle_deg


def _load():
    return load_bench("classical_baseline")


_AXIS = np.array([0.3, -0.8, 0.5])
R_GT = axis_angle_to_matrix(_AXIS / np.linalg.norm(_AXIS) * np.deg2rad(130.0))
T_GT = np.array([0.03, -0.02, 0.65])


def test_pose_from_transform_both_directions():
    cb = _load()
    pts = np.random.default_rng(0).normal(size=(50, 3)) * 0.05
    cam = pts @ R_GT.T + T_GT
    T_m2c = cb.transform_from_pose(R_GT, T_GT)  # open3d result with the model as source
    T_c2m = np.linalg.inv(T_m2c)  # ... with the observed cloud as source
    for T, source in ((T_m2c, "model"), (T_c2m, "observed")):
        R, t = cb.pose_from_transform(T, source)
        np.testing.assert_allclose(R, R_GT, atol=1e-12)
        np.testing.assert_allclose(t, T_GT, atol=1e-12)
        np.testing.assert_allclose(pts @ R.T + t, cam, atol=1e-12)  # X_cam = R X_obj + t
    with pytest.raises(ValueError):
        cb.pose_from_transform(T_m2c, "camera")


def _boxes_mesh(o3d):
    """An asymmetric object of three boxes (about 13 x 6 x 9 cm), centred, as (vertices, faces)."""
    mesh = o3d.geometry.TriangleMesh()
    for size, corner in (
        ((0.10, 0.06, 0.04), (0.0, 0.0, 0.0)),
        ((0.03, 0.03, 0.05), (0.0, 0.0, 0.04)),
        ((0.03, 0.02, 0.02), (0.10, 0.04, 0.0)),
    ):
        box = o3d.geometry.TriangleMesh.create_box(*size)
        box.translate(corner)
        mesh += box
    v = np.asarray(mesh.vertices)
    return v - v.mean(axis=0), np.asarray(mesh.triangles)


@pytest.mark.parametrize("direction", ["obs-to-model", "model-to-obs"])
def test_register_recovers_known_pose(direction):
    # exc_type=ImportError: on a fresh Debian the wheel is installed but its import fails with an
    # ImportError (libusb-1.0.so.0 missing: `apt-get install libusb-1.0-0`), not ModuleNotFoundError.
    o3d = pytest.importorskip(
        "open3d",
        exc_type=ImportError,
        reason="open3d (the baseline extra) does not import here; see bench/classical_baseline.py",
    )
    cb = _load()
    o3d.utility.set_max_threads(1)
    o3d.utility.random.seed(0)
    v, f = _boxes_mesh(o3d)
    diameter = float(np.max(np.linalg.norm(v[:, None] - v[None], axis=-1)))
    params = cb.BaselineParams(direction=direction)
    model = cb.model_cloud_from_mesh(v, f, diameter, params, seed=0)

    # The observation: a different surface sample, posed, keeping the side that faces the camera.
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f))
    o3d.utility.random.seed(7)
    sample = mesh.sample_points_uniformly(number_of_points=20000, use_triangle_normal=True)
    cam = np.asarray(sample.points) @ R_GT.T + T_GT
    normals_cam = np.asarray(sample.normals) @ R_GT.T
    visible = np.einsum("ij,ij->i", normals_cam, -cam) > 0
    assert 0.2 < visible.mean() < 0.8

    o3d.utility.random.seed(1)
    res = cb.register(model, cam[visible], params)
    assert geodesic_angle_deg(res["R"], R_GT) < 1.0
    assert np.linalg.norm(res["t_m"] - T_GT) < 0.002
    assert res["fitness"] > 0.5 and res["ms"] > 0
