"""Small meshes the tests build (numpy only: importable by the base-install tests, make test-fast)."""

import numpy as np


def box_mesh_mm(sx, sy, sz, dtype=np.float32):
    """An axis-aligned box centred at the origin: 8 vertices, 12 triangles (any unit, despite the name)."""
    v = np.array([[x, y, z] for x in (-sx / 2, sx / 2) for y in (-sy / 2, sy / 2) for z in (-sz / 2, sz / 2)], dtype)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    f = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))], np.int32)
    return v, f
