"""Rotation conversions on SO(3), batched over leading dimensions, numpy only.

Conventions (see ``dclpose/core/__init__.py``): rotation matrices act on column vectors,
``X_cam = R @ X_obj + t``; quaternions are ``quat_wxyz`` = (w, x, y, z) with ``w >= 0``
on output; axis-angle is the 3-vector ``axis * angle`` (radians); the 6D representation is
the first two *columns* of R, ``[R[..., :, 0], R[..., :, 1]]`` concatenated to shape (..., 6).

Every function accepts leading batch dimensions (``(..., 3, 3)``, ``(..., 4)``, ...),
computes in float64 and raises ``ValueError`` naming the shape it got when the trailing
dimensions are wrong.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "quat_wxyz_to_matrix",
    "matrix_to_quat_wxyz",
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "rotation_6d_to_matrix",
    "matrix_to_rotation_6d",
    "geodesic_angle_deg",
    "random_rotations",
    "is_rotation_matrix",
    "project_to_so3",
    "orthonormalize",
]

_EPS = 1e-12


def _as_array(x, tail: tuple[int, ...], name: str) -> np.ndarray:
    """Return ``x`` as float64 with trailing shape ``tail``; raise ValueError otherwise."""
    a = np.asarray(x, dtype=np.float64)
    if a.ndim < len(tail) or a.shape[a.ndim - len(tail) :] != tail:
        want = "(..., " + ", ".join(str(d) for d in tail) + ")"
        raise ValueError(f"{name} must have shape {want}, got shape {a.shape}")
    return a


def quat_wxyz_to_matrix(quat_wxyz) -> np.ndarray:
    """Return the rotation matrices (..., 3, 3) of quaternions (w, x, y, z).

    Args:
        quat_wxyz: (..., 4) quaternions, scalar first. Need not be unit: each is
            normalised first. q and -q give the same matrix.

    Returns:
        (..., 3, 3) float64 rotation matrices.

    Raises:
        ValueError: wrong shape, or a quaternion of (near) zero norm.
    """
    q = _as_array(quat_wxyz, (4,), "quat_wxyz")
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(~np.isfinite(norm)) or np.any(norm < _EPS):
        raise ValueError(f"quat_wxyz of shape {q.shape} contains a zero or non-finite quaternion")
    w, x, y, z = np.moveaxis(q / norm, -1, 0)
    r = np.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return r.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat_wxyz(R) -> np.ndarray:
    """Return unit quaternions (..., 4), (w, x, y, z) with w >= 0, of rotation matrices.

    Robust in every branch (Shepperd's method): for each matrix the quaternion is built from
    the row of the symmetric 4x4 system with the largest diagonal term, so 180-degree turns
    (w = 0) are exact. When w == 0 both q and -q satisfy w >= 0; which one is returned is
    unspecified (compare quaternions up to sign).

    Args:
        R: (..., 3, 3) rotation matrices (assumed orthonormal with det +1).

    Returns:
        (..., 4) float64 unit quaternions, scalar first, ``w >= 0``.
    """
    m = _as_array(R, (3, 3), "R")
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    # 4|w|^2, 4|x|^2, 4|y|^2, 4|z|^2 (up to the factor 4): the diagonal of the 4x4 system.
    diag = np.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22],
        axis=-1,
    )
    # Row k of `cand` is 4 * q_k * q; pick the k with the largest |q_k|.
    cand = np.stack(
        [
            np.stack([diag[..., 0], m21 - m12, m02 - m20, m10 - m01], axis=-1),
            np.stack([m21 - m12, diag[..., 1], m10 + m01, m02 + m20], axis=-1),
            np.stack([m02 - m20, m10 + m01, diag[..., 2], m21 + m12], axis=-1),
            np.stack([m10 - m01, m02 + m20, m21 + m12, diag[..., 3]], axis=-1),
        ],
        axis=-2,
    )
    best = np.argmax(diag, axis=-1)
    q = np.take_along_axis(cand, best[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def axis_angle_to_matrix(axis_angle) -> np.ndarray:
    """Return rotation matrices (..., 3, 3) of axis-angle vectors (axis * angle, radians).

    Goes through the quaternion (cos(a/2), sin(a/2)/a * v), with a Taylor expansion of
    sin(a/2)/a near a = 0, so it is exact for tiny and zero angles and for any angle.

    Args:
        axis_angle: (..., 3) rotation vectors; the norm is the angle in radians.

    Returns:
        (..., 3, 3) float64 rotation matrices.
    """
    v = _as_array(axis_angle, (3,), "axis_angle")
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    half = 0.5 * angle
    small = angle < 1e-4
    safe = np.where(small, 1.0, angle)
    # sin(a/2)/a = 1/2 - a^2/48 + a^4/3840 - ...
    k = np.where(small, 0.5 - angle**2 / 48.0 + angle**4 / 3840.0, np.sin(half) / safe)
    q = np.concatenate([np.cos(half), k * v], axis=-1)
    return quat_wxyz_to_matrix(q)


def matrix_to_axis_angle(R) -> np.ndarray:
    """Return axis-angle vectors (..., 3), axis * angle with angle in [0, pi] radians.

    Computed from the robust quaternion: angle = 2 atan2(|xyz|, w) with w >= 0, which is
    well conditioned near 0 (Taylor expansion) and near pi (where the axis sign is
    arbitrary: v and -v are the same rotation when the angle is pi).

    Args:
        R: (..., 3, 3) rotation matrices.

    Returns:
        (..., 3) float64 rotation vectors, norm = angle in radians.
    """
    q = matrix_to_quat_wxyz(R)
    w, xyz = q[..., :1], q[..., 1:]
    s = np.linalg.norm(xyz, axis=-1, keepdims=True)
    small = s < 1e-6
    safe_s = np.where(small, 1.0, s)
    safe_w = np.where(small, w, 1.0)  # w ~ 1 where s is small
    # For small s (w ~ 1): 2 atan2(s, w) / s = (2 / w) (1 - s^2 / (3 w^2) + ...).
    factor = np.where(small, 2.0 / safe_w * (1.0 - s**2 / (3.0 * safe_w**2)), 2.0 * np.arctan2(s, w) / safe_s)
    return factor * xyz


def rotation_6d_to_matrix(rot_6d) -> np.ndarray:
    """Return rotation matrices (..., 3, 3) from 6D vectors by Gram-Schmidt (Zhou et al. 2019).

    Args:
        rot_6d: (..., 6) = [a1, a2], two 3-vectors that become the first two *columns* of R
            after Gram-Schmidt: b1 = a1/|a1|, b2 = normalised (a2 - (b1.a2) b1), b3 = b1 x b2.

    Returns:
        (..., 3, 3) float64 rotation matrices with columns (b1, b2, b3).

    Raises:
        ValueError: wrong shape, or a1 zero / a2 parallel to a1 (no unique rotation).
    """
    d = _as_array(rot_6d, (6,), "rot_6d")
    a1, a2 = d[..., :3], d[..., 3:]
    n1 = np.linalg.norm(a1, axis=-1, keepdims=True)
    if np.any(~(n1 > _EPS)):
        raise ValueError(f"rot_6d of shape {d.shape} has a zero or non-finite first column")
    b1 = a1 / n1
    u2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    n2 = np.linalg.norm(u2, axis=-1, keepdims=True)
    if np.any(~(n2 > _EPS)):
        raise ValueError(f"rot_6d of shape {d.shape} has a second column parallel to the first")
    b2 = u2 / n2
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)


def matrix_to_rotation_6d(R) -> np.ndarray:
    """Return the 6D representation (..., 6) = [R[..., :, 0], R[..., :, 1]] of rotations.

    Args:
        R: (..., 3, 3) rotation matrices.

    Returns:
        (..., 6) float64: first column of R followed by its second column.
    """
    m = _as_array(R, (3, 3), "R")
    return np.concatenate([m[..., :, 0], m[..., :, 1]], axis=-1)


def geodesic_angle_deg(R_a, R_b) -> np.ndarray:
    """Return the geodesic angle (...) in degrees between rotations, in [0, 180].

    angle = arccos(clip((trace(R_a^T R_b) - 1) / 2, -1, 1)). Broadcasts over leading dims.

    Args:
        R_a: (..., 3, 3) rotation matrices.
        R_b: (..., 3, 3) rotation matrices (broadcastable against R_a).

    Returns:
        (...) float64 angles in degrees (a numpy scalar for single matrices).
    """
    a = _as_array(R_a, (3, 3), "R_a")
    b = _as_array(R_b, (3, 3), "R_b")
    trace = np.sum(a * b, axis=(-2, -1))  # trace(A^T B) = sum_ij A_ij B_ij
    return np.degrees(np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0)))


def random_rotations(n: int, rng=None) -> np.ndarray:
    """Return n rotation matrices (n, 3, 3) drawn uniformly (Haar measure) on SO(3).

    Normalised 4D standard-normal vectors are uniform on S^3, hence uniform unit
    quaternions, hence uniform rotations.

    Args:
        n: number of rotations (>= 0).
        rng: ``numpy.random.Generator``, an int seed, or None (fresh entropy).

    Returns:
        (n, 3, 3) float64 rotation matrices.
    """
    if int(n) != n or n < 0:
        raise ValueError(f"n must be a non-negative integer, got {n!r}")
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    q = gen.standard_normal((int(n), 4))
    # A draw of exactly zero norm has probability 0; redraw defensively anyway.
    while np.any(bad := np.linalg.norm(q, axis=-1) < 1e-9):
        q[bad] = gen.standard_normal((int(bad.sum()), 4))
    return quat_wxyz_to_matrix(q)


def is_rotation_matrix(R, atol: float = 1e-6) -> np.ndarray:
    """Return a bool array (...) telling which matrices satisfy R R^T = I and det R = +1.

    Args:
        R: (..., 3, 3) matrices.
        atol: absolute tolerance on every entry of R R^T - I and on det R - 1.

    Returns:
        (...) bool array (a numpy bool for a single matrix); use ``.all()`` for one answer.
    """
    m = _as_array(R, (3, 3), "R")
    eye_err = np.abs(m @ np.swapaxes(m, -1, -2) - np.eye(3)).max(axis=(-2, -1))
    det_err = np.abs(np.linalg.det(m) - 1.0)
    ok = (eye_err <= atol) & (det_err <= atol)
    return ok & np.all(np.isfinite(m), axis=(-2, -1))


def project_to_so3(M) -> np.ndarray:
    """Return the nearest rotation (..., 3, 3) to each matrix in the Frobenius norm.

    SVD M = U S V^T; R = U diag(1, 1, d) V^T with d = sign(det(U V^T)), so det R = +1
    even when M is a reflection.

    Args:
        M: (..., 3, 3) arbitrary real matrices (e.g. a noisy rotation or a network output).

    Returns:
        (..., 3, 3) float64 rotation matrices.
    """
    m = _as_array(M, (3, 3), "M")
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    d = np.where(d == 0, 1.0, d)
    u = u.copy()
    u[..., :, 2] *= d[..., None]
    return u @ vt


def orthonormalize(M) -> np.ndarray:
    """Return the nearest rotation (..., 3, 3); alias of :func:`project_to_so3`."""
    return project_to_so3(M)
