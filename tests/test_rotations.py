"""Tests for dclpose.core.rotations: known values, 180-degree turns, round trips, errors."""

import numpy as np
import pytest

from dclpose.core import rotations as rot

# One tolerance table for the whole file.
TOL = {
    "exact": 1e-12,  # closed-form known values
    "round_trip": 1e-9,  # float64 conversions there and back
    "ortho": 1e-12,  # R R^T = I, det = +1
    "angle_deg": 1e-6,  # geodesic angles of known pairs (arccos loses precision near 0/180)
    "uniform_mean": 0.02,  # |mean of R entries| over 20000 uniform rotations
}

RZ90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
Q_RZ90 = np.array([np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5)])
OBLIQUE = np.array([1.0, 2.0, -2.0]) / 3.0  # unit axis


def _rot180(axis):
    """R = 2 a a^T - I, the half turn about unit axis a."""
    a = np.asarray(axis, float)
    return 2.0 * np.outer(a, a) - np.eye(3)


HALF_TURNS = {
    "x": (np.array([1.0, 0, 0]), np.diag([1.0, -1.0, -1.0])),
    "y": (np.array([0, 1.0, 0]), np.diag([-1.0, 1.0, -1.0])),
    "z": (np.array([0, 0, 1.0]), np.diag([-1.0, -1.0, 1.0])),
    "oblique": (OBLIQUE, _rot180(OBLIQUE)),
}


def _quat_close(q1, q2, atol):
    """Quaternions equal up to sign."""
    q1, q2 = np.asarray(q1), np.asarray(q2)
    err = np.minimum(np.abs(q1 - q2).max(axis=-1), np.abs(q1 + q2).max(axis=-1))
    return bool(np.all(err <= atol))


@pytest.fixture(scope="module")
def random_R():
    return rot.random_rotations(1000, np.random.default_rng(0))


# --- known values ----------------------------------------------------------------------


def test_90_about_z_known_values():
    np.testing.assert_allclose(rot.quat_wxyz_to_matrix(Q_RZ90), RZ90, atol=TOL["exact"])
    np.testing.assert_allclose(rot.matrix_to_quat_wxyz(RZ90), Q_RZ90, atol=TOL["exact"])
    aa = rot.matrix_to_axis_angle(RZ90)
    np.testing.assert_allclose(aa, [0, 0, np.pi / 2], atol=TOL["exact"])
    np.testing.assert_allclose(rot.axis_angle_to_matrix([0, 0, np.pi / 2]), RZ90, atol=TOL["exact"])
    np.testing.assert_allclose(rot.matrix_to_rotation_6d(RZ90), [0, 1, 0, -1, 0, 0])
    np.testing.assert_allclose(rot.rotation_6d_to_matrix([0, 1, 0, -1, 0, 0]), RZ90, atol=TOL["exact"])
    # X_cam = R X_obj: the object x axis maps to camera y.
    np.testing.assert_allclose(RZ90 @ [1, 0, 0], [0, 1, 0])


def test_identity_everywhere():
    eye = np.eye(3)
    np.testing.assert_allclose(rot.matrix_to_quat_wxyz(eye), [1, 0, 0, 0])
    np.testing.assert_allclose(rot.matrix_to_axis_angle(eye), [0, 0, 0], atol=TOL["exact"])
    np.testing.assert_allclose(rot.axis_angle_to_matrix([0, 0, 0]), eye)
    assert rot.geodesic_angle_deg(eye, eye) == 0.0


def test_unnormalised_quaternion_is_normalised():
    np.testing.assert_allclose(rot.quat_wxyz_to_matrix(5.0 * Q_RZ90), RZ90, atol=TOL["exact"])
    np.testing.assert_allclose(rot.quat_wxyz_to_matrix(-Q_RZ90), RZ90, atol=TOL["exact"])


@pytest.mark.parametrize("name", list(HALF_TURNS))
def test_half_turns_through_every_conversion(name):
    axis, R = HALF_TURNS[name]
    np.testing.assert_allclose(rot.axis_angle_to_matrix(np.pi * axis), R, atol=TOL["exact"])
    q = rot.matrix_to_quat_wxyz(R)
    assert q[0] >= 0 and abs(q[0]) < TOL["exact"]
    assert _quat_close(q, np.concatenate([[0.0], axis]), TOL["exact"])
    np.testing.assert_allclose(rot.quat_wxyz_to_matrix(q), R, atol=TOL["exact"])
    aa = rot.matrix_to_axis_angle(R)
    assert abs(np.linalg.norm(aa) - np.pi) < TOL["exact"]
    assert min(np.abs(aa - np.pi * axis).max(), np.abs(aa + np.pi * axis).max()) < TOL["exact"]
    np.testing.assert_allclose(rot.axis_angle_to_matrix(aa), R, atol=TOL["exact"])
    np.testing.assert_allclose(rot.rotation_6d_to_matrix(rot.matrix_to_rotation_6d(R)), R, atol=TOL["exact"])
    assert abs(rot.geodesic_angle_deg(R, np.eye(3)) - 180.0) < TOL["angle_deg"]


def test_near_pi_and_near_zero_angles():
    for angle in [1e-12, 1e-7, 1e-3, np.pi - 1e-7, np.pi - 1e-12]:
        aa = angle * OBLIQUE
        R = rot.axis_angle_to_matrix(aa)
        assert rot.is_rotation_matrix(R, atol=TOL["ortho"])
        back = rot.matrix_to_axis_angle(R)
        np.testing.assert_allclose(back, aa, atol=TOL["round_trip"], rtol=0)
        np.testing.assert_allclose(rot.axis_angle_to_matrix(back), R, atol=TOL["round_trip"])


# --- round trips on random rotations ------------------------------------------------------


def test_random_rotations_are_rotations(random_R):
    assert random_R.shape == (1000, 3, 3)
    np.testing.assert_allclose(
        random_R @ np.swapaxes(random_R, -1, -2), np.broadcast_to(np.eye(3), random_R.shape), atol=TOL["ortho"]
    )
    np.testing.assert_allclose(np.linalg.det(random_R), 1.0, atol=TOL["ortho"])
    assert rot.is_rotation_matrix(random_R).all()


def test_round_trip_quaternion(random_R):
    q = rot.matrix_to_quat_wxyz(random_R)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=TOL["exact"])
    np.testing.assert_allclose(rot.quat_wxyz_to_matrix(q), random_R, atol=TOL["round_trip"])
    # quaternion -> matrix -> quaternion: equal up to sign
    q_in = np.random.default_rng(1).standard_normal((1000, 4))
    q_in /= np.linalg.norm(q_in, axis=-1, keepdims=True)
    assert _quat_close(rot.matrix_to_quat_wxyz(rot.quat_wxyz_to_matrix(q_in)), q_in, TOL["round_trip"])


def test_round_trip_axis_angle(random_R):
    aa = rot.matrix_to_axis_angle(random_R)
    assert np.all(np.linalg.norm(aa, axis=-1) <= np.pi + TOL["exact"])
    np.testing.assert_allclose(rot.axis_angle_to_matrix(aa), random_R, atol=TOL["round_trip"])


def test_round_trip_6d(random_R):
    d6 = rot.matrix_to_rotation_6d(random_R)
    assert d6.shape == (1000, 6)
    np.testing.assert_allclose(rot.rotation_6d_to_matrix(d6), random_R, atol=TOL["round_trip"])


def test_6d_gram_schmidt_of_non_orthonormal_input():
    R = rot.rotation_6d_to_matrix([2.0, 0, 0, 1.0, 3.0, 0])
    np.testing.assert_allclose(R, np.eye(3), atol=TOL["exact"])


def test_batched_leading_dims(random_R):
    Rb = random_R[:24].reshape(2, 3, 4, 3, 3)
    assert rot.matrix_to_quat_wxyz(Rb).shape == (2, 3, 4, 4)
    assert rot.matrix_to_axis_angle(Rb).shape == (2, 3, 4, 3)
    assert rot.matrix_to_rotation_6d(Rb).shape == (2, 3, 4, 6)
    assert rot.rotation_6d_to_matrix(rot.matrix_to_rotation_6d(Rb)).shape == Rb.shape
    assert rot.geodesic_angle_deg(Rb, np.eye(3)).shape == (2, 3, 4)
    assert rot.is_rotation_matrix(Rb).shape == (2, 3, 4)


# --- geodesic angle, projection, uniformity ---------------------------------------------


def test_geodesic_angle_known_pairs():
    assert abs(rot.geodesic_angle_deg(np.eye(3), RZ90) - 90.0) < TOL["angle_deg"]
    assert abs(rot.geodesic_angle_deg(RZ90, RZ90.T) - 180.0) < TOL["angle_deg"]
    for deg in [0.5, 30.0, 120.0, 179.0]:
        R = rot.axis_angle_to_matrix(np.radians(deg) * OBLIQUE)
        assert abs(rot.geodesic_angle_deg(R, np.eye(3)) - deg) < TOL["angle_deg"]
        # left-invariant: angle(A R, A) = angle(R, I)
        assert abs(rot.geodesic_angle_deg(RZ90 @ R, RZ90) - deg) < TOL["angle_deg"]


def test_project_to_so3():
    rng = np.random.default_rng(2)
    R = rot.random_rotations(50, rng)
    noisy = R + 1e-3 * rng.standard_normal(R.shape)
    P = rot.project_to_so3(noisy)
    assert rot.is_rotation_matrix(P, atol=1e-12).all()
    assert np.all(rot.geodesic_angle_deg(P, R) < 1.0)
    np.testing.assert_allclose(rot.project_to_so3(R), R, atol=TOL["round_trip"])
    # a reflection is mapped to a proper rotation (det +1)
    P = rot.orthonormalize(np.diag([1.0, 1.0, -1.0]))
    assert rot.is_rotation_matrix(P)
    assert not rot.is_rotation_matrix(np.diag([1.0, 1.0, -1.0]))
    assert not rot.is_rotation_matrix(2 * np.eye(3))


def test_random_rotations_uniform_and_seeded():
    R = rot.random_rotations(20000, np.random.default_rng(3))
    assert np.abs(R.mean(axis=0)).max() < TOL["uniform_mean"]
    # Haar measure: angle density (1 - cos a) / pi, so E[cos a] = -1/2, i.e. E[trace] = 0.
    assert abs(np.trace(R, axis1=-2, axis2=-1).mean()) < 3 * TOL["uniform_mean"]
    np.testing.assert_array_equal(rot.random_rotations(5, 7), rot.random_rotations(5, 7))
    assert rot.random_rotations(0, 0).shape == (0, 3, 3)


# --- errors ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "fn, bad",
    [
        (rot.quat_wxyz_to_matrix, np.zeros(3)),
        (rot.matrix_to_quat_wxyz, np.zeros((3, 4))),
        (rot.axis_angle_to_matrix, np.zeros(4)),
        (rot.matrix_to_axis_angle, np.zeros(9)),
        (rot.rotation_6d_to_matrix, np.zeros((2, 5))),
        (rot.matrix_to_rotation_6d, np.zeros((2, 3))),
        (rot.is_rotation_matrix, np.zeros((4, 4))),
        (rot.project_to_so3, np.zeros(3)),
    ],
)
def test_bad_shapes_raise_with_shape_in_message(fn, bad):
    with pytest.raises(ValueError, match=re_shape(bad.shape)):
        fn(bad)


def re_shape(shape):
    """Regex that matches the repr of a shape tuple in an error message."""
    return "got shape " + str(tuple(shape)).replace("(", r"\(").replace(")", r"\)")


def test_other_errors():
    with pytest.raises(ValueError, match="zero"):
        rot.quat_wxyz_to_matrix([0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="parallel"):
        rot.rotation_6d_to_matrix([1.0, 0, 0, 2.0, 0, 0])
    with pytest.raises(ValueError, match="zero"):
        rot.rotation_6d_to_matrix([0.0, 0, 0, 1.0, 0, 0])
    with pytest.raises(ValueError, match="shape"):
        rot.geodesic_angle_deg(np.eye(3), np.eye(4))
    with pytest.raises(ValueError):
        rot.random_rotations(-1)
