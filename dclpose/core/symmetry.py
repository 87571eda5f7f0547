"""Object symmetry transformations (the set bop_toolkit's ``get_symmetry_transformations`` builds).

A symmetry (R_s, t_s) maps the model onto itself: the poses (R, t) and (R R_s, R t_s + t) look
the same. Units are metres; ``dclpose.core.bop.models`` converts BOP's millimetres.

Order of the returned set, as in bop_toolkit: identity first, then each discrete symmetry; every
one of those is combined with every sampled rotation of each continuous symmetry
(R = R_c R_d, t = R_c t_d + t_c). Continuous symmetries are sampled with ``n`` equal steps over
2 pi, the first step being the identity rotation.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["symmetry_transformations", "continuous_steps", "axis_angle_matrix"]

# bop_toolkit's default: a vertex travels at most 1 % of the diameter between consecutive samples.
DEFAULT_MAX_SYM_DISC_STEP = 0.01


def axis_angle_matrix(axis, angle_rad: float) -> np.ndarray:
    """Rotation matrix (3, 3) for a right-handed rotation about ``axis`` (normalised here)."""
    a = np.asarray(axis, np.float64).reshape(3)
    norm = np.linalg.norm(a)
    if norm == 0:
        raise ValueError("symmetry axis has zero length")
    x, y, z = a / norm
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + math.sin(angle_rad) * k + (1.0 - math.cos(angle_rad)) * (k @ k)


def continuous_steps(
    max_sym_disc_step_rad: float | None = None,
    diameter_m: float | None = None,
    max_disc_error_m: float | None = None,
    max_sym_disc_step: float = DEFAULT_MAX_SYM_DISC_STEP,
) -> int:
    """Number of samples over 2 pi for one continuous symmetry.

    - ``max_sym_disc_step_rad``: the largest angle between consecutive samples.
    - else ``diameter_m`` and ``max_disc_error_m``: a point at radius diameter / 2 from the axis
      moves at most ``max_disc_error_m`` between consecutive samples.
    - else bop_toolkit's rule with ``max_sym_disc_step`` as a fraction of the diameter:
      ceil(pi / max_sym_disc_step) samples (315 for the default 0.01).
    """
    if max_sym_disc_step_rad is not None:
        if not max_sym_disc_step_rad > 0:
            raise ValueError("max_sym_disc_step_rad must be > 0")
        return max(1, int(math.ceil(2.0 * math.pi / max_sym_disc_step_rad)))
    if diameter_m is not None and max_disc_error_m is not None:
        if not (diameter_m > 0 and max_disc_error_m > 0):
            raise ValueError("diameter_m and max_disc_error_m must be > 0")
        return max(1, int(math.ceil(math.pi * diameter_m / max_disc_error_m)))
    if not max_sym_disc_step > 0:
        raise ValueError("max_sym_disc_step must be > 0")
    return max(1, int(math.ceil(math.pi / max_sym_disc_step)))


def _continuous_items(symmetries_continuous_m):
    for sym in symmetries_continuous_m or []:
        if isinstance(sym, dict):
            axis, offset = sym["axis"], sym.get("offset", (0.0, 0.0, 0.0))
        else:
            axis, offset = sym
        yield np.asarray(axis, np.float64).reshape(3), np.asarray(offset, np.float64).reshape(3)


def symmetry_transformations(
    symmetries_discrete_m=None,
    symmetries_continuous_m=None,
    max_sym_disc_step_rad: float | None = None,
    *,
    diameter_m: float | None = None,
    max_disc_error_m: float | None = None,
    max_sym_disc_step: float = DEFAULT_MAX_SYM_DISC_STEP,
):
    """All symmetry transformations as ``(R (S, 3, 3), t (S, 3))`` in metres.

    ``symmetries_discrete_m``: (K, 4, 4) or (K, 16) row-major transforms, translation in metres.
    ``symmetries_continuous_m``: iterable of ``(axis (3,), offset_m (3,))`` or dicts
    ``{"axis": ..., "offset": ...}`` in metres. The sampling step: see ``continuous_steps``.
    """
    disc_R_list, disc_t_list = [np.eye(3)], [np.zeros(3)]
    if symmetries_discrete_m is not None:
        d = np.asarray(symmetries_discrete_m, np.float64)
        if d.size:
            d = d.reshape(-1, 4, 4)
            disc_R_list += list(d[:, :3, :3])
            disc_t_list += list(d[:, :3, 3])
    disc_R, disc_t = np.stack(disc_R_list), np.stack(disc_t_list)

    cont = list(_continuous_items(symmetries_continuous_m))
    if not cont:
        return disc_R, disc_t
    n = continuous_steps(max_sym_disc_step_rad, diameter_m, max_disc_error_m, max_sym_disc_step)
    cont_R_list: list[np.ndarray] = []
    cont_t_list: list[np.ndarray] = []
    for axis, offset in cont:
        for i in range(n):
            r = axis_angle_matrix(axis, i * 2.0 * math.pi / n)
            cont_R_list.append(r)
            cont_t_list.append(offset - r @ offset)  # rotation about the axis through ``offset``
    cont_R, cont_t = np.stack(cont_R_list), np.stack(cont_t_list)
    # For every discrete d (outer) and continuous c (inner): R = Rc Rd, t = Rc td + tc.
    R = np.einsum("cij,djk->dcik", cont_R, disc_R).reshape(-1, 3, 3)
    t = (np.einsum("cij,dj->dci", cont_R, disc_t) + cont_t[None]).reshape(-1, 3)
    return R, t
