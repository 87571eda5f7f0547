"""Onboarding time by mesh size and shape, against a real service process (docs/API.md, POST /v1/objects).

Starts ``python -m dclpose.service`` on 127.0.0.1 (the demo model, onboarding into a temporary
folder), then onboards generated binary PLY meshes (millimetres) of the given vertex counts and
prints, per mesh, the answer's status and code (or diameter, exact or approximate) and the wall
time of the request. Shapes:

- ``torus``: a ring grid (CAD-like: most vertices far inside the diameter's search);
- ``box``: a finely subdivided box surface (vertices on six faces);
- ``sphere``: a UV sphere (every vertex on the convex hull: the exact diameter's slow case).

Bounded: one request per mesh, each with a timeout.

    .venv/bin/python bench/onboard_time.py --vertices 300000 2000000 --shapes torus box sphere
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

from dclpose.clients.demo import running_service
from dclpose.core.ply import Mesh, write_ply

ROOT = Path(__file__).resolve().parents[1]


def grid_faces(rows: int, cols: int, wrap_cols: bool, wrap_rows: bool) -> np.ndarray:
    """Two triangles per cell of a rows x cols vertex grid (indices row * cols + col)."""
    r, c = np.meshgrid(
        np.arange(rows if wrap_rows else rows - 1), np.arange(cols if wrap_cols else cols - 1), indexing="ij"
    )
    a = r * cols + c
    b = r * cols + (c + 1) % cols
    d = ((r + 1) % rows) * cols + c
    e = ((r + 1) % rows) * cols + (c + 1) % cols
    return np.concatenate([np.stack([a, b, e], -1).reshape(-1, 3), np.stack([a, e, d], -1).reshape(-1, 3)])


def make_mesh(shape: str, n: int) -> Mesh:
    """A mesh of about n vertices, about 100 mm across, in millimetres."""
    side = max(3, int(np.sqrt(n)))
    if shape == "torus":
        u, v = np.meshgrid(
            np.linspace(0, 2 * np.pi, side, endpoint=False),
            np.linspace(0, 2 * np.pi, side, endpoint=False),
            indexing="ij",
        )
        R, r = 40.0, 10.0
        pts = np.stack([(R + r * np.cos(v)) * np.cos(u), (R + r * np.cos(v)) * np.sin(u), r * np.sin(v)], -1)
        faces = grid_faces(side, side, True, True)
    elif shape == "sphere":
        th, ph = np.meshgrid(
            np.linspace(0.01, np.pi - 0.01, side), np.linspace(0, 2 * np.pi, side, endpoint=False), indexing="ij"
        )
        pts = 50.0 * np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)
        faces = grid_faces(side, side, True, False)
    elif shape == "box":  # six faces, each a grid (edges duplicated: harmless for onboarding)
        k = max(2, int(np.sqrt(n / 6)))
        g = np.linspace(-40.0, 40.0, k)
        a, b = np.meshgrid(g, g, indexing="ij")
        a, b = a.ravel(), b.ravel()
        f = grid_faces(k, k, False, False)
        parts, fs = [], []
        for axis in range(3):
            for sign in (-40.0, 40.0):
                q = np.empty((len(a), 3))
                q[:, axis] = sign
                q[:, (axis + 1) % 3], q[:, (axis + 2) % 3] = a, b
                fs.append(f + sum(len(x) for x in parts))
                parts.append(q)
        return Mesh(np.concatenate(parts).astype(np.float32), np.concatenate(fs).astype(np.int32))
    else:
        raise ValueError(shape)
    return Mesh(pts.reshape(-1, 3).astype(np.float32), faces.astype(np.int32))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vertices", type=int, nargs="+", default=[300_000, 2_000_000])
    ap.add_argument("--shapes", nargs="+", default=["torus", "box", "sphere"], choices=("torus", "box", "sphere"))
    ap.add_argument("--timeout-s", type=float, default=300.0, help="per onboarding request")
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="onboard-time-"))
    log = tmp / "service.log"
    env = {
        "POSE_LOG_LEVEL": "INFO",
        "POSE_ONBOARD_DIR": str(tmp / "onboarded"),
        "POSE_MAX_UPLOAD_BYTES": str(256 * 2**20),
    }
    rows = []
    with running_service(ROOT / "artifacts" / "demo", 1, 240.0, env, log) as url:
        for n in args.vertices:
            for shape in args.shapes:
                mesh = make_mesh(shape, n)
                path = tmp / f"{shape}_{n}.ply"
                write_ply(path, mesh.vertices, mesh.faces)
                t1 = time.perf_counter()
                with path.open("rb") as fh:
                    r = httpx.post(
                        url + "/v1/objects",
                        files={"mesh": (path.name, fh)},
                        data={"mesh_unit": "mm"},
                        timeout=args.timeout_s,
                    )
                dt = time.perf_counter() - t1
                body = r.json()
                if r.status_code >= 400:
                    code = body.get("code", "")
                else:  # the diameter, and whether it is exact (no approximate_diameter warning)
                    approx = any(w["code"] == "approximate_diameter" for w in body.get("warnings", []))
                    code = f"object {body.get('object_id')}, {body.get('diameter_mm'):.4f} mm" + (
                        " (approximate_diameter)" if approx else " (exact)"
                    )
                rows.append((shape, len(mesh.vertices), path.stat().st_size / 2**20, r.status_code, code, dt))
                print(f"{shape} {len(mesh.vertices)}: {r.status_code} {code} {dt:.1f} s", flush=True)
    print("\n| shape | vertices | PLY (MiB) | status | answer | wall time (s) |\n|---|---:|---:|---:|---|---:|")
    for shape, nv, mib, st, code, dt in rows:
        print(f"| {shape} | {nv:,} | {mib:.1f} | {st} | {code} | {dt:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
