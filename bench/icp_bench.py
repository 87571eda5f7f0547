"""Cost and accuracy of the ICP refinement (dclpose.core.icp) per object, on one core.

Usage:
    python bench/icp_bench.py                              # the demo objects (artifacts/demo/models)
    python bench/icp_bench.py --models data/demo/models --points 512 1000 1500 --iters 5 10 15
    python bench/icp_bench.py --quick                      # a few targets: checks the script

What it does, for every object of a BOP models folder:

1. builds the object's ICP model once (``build_icp_model``: dense surface sample with face normals,
   nearest-point voxel grid, neighbour table) and reports the build time, the model's size, the
   grid and the voxel;
2. renders ``--views`` synthetic partial views (a z-buffer of a dense surface sample at a random pose
   0.45-0.8 m in front of a 640 x 480, f = 600 px camera: back faces culled, self-occlusion
   resolved per pixel), adds depth noise (``--noise-mm``, along the viewing ray) and ``--outliers``
   (a fraction of background points on a plane 3 cm behind the object, bled in on one side of its
   silhouette), and perturbs the true pose by ``--perturb-mm`` / ``--perturb-deg`` (random
   directions), the network's pose stand-in;
3. times ``refine_pose`` for each number of observed points (``--points``, drawn from the view)
   and iteration budget (``--iters``), ``--reps`` times each, and reports the CPU time per object
   (``time.process_time``: the work on one core, whatever else the machine runs), the wall time
   (median, best, p90 over objects and views), the mean iterations, and the pose error after ICP
   (translation mm, rotation deg: the demo's symmetric objects are compared modulo their declared
   symmetries).

BLAS and OpenMP are pinned to one thread (environment variables set before numpy is imported,
and threadpoolctl where it is installed). The load average is printed: on a shared machine the
times are an upper bound.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dclpose.core.bop.models import model_path, read_models_info  # noqa: E402
from dclpose.core.feature_cache import load_mesh_m  # noqa: E402
from dclpose.core.icp import IcpParams, build_icp_model, refine_pose  # noqa: E402
from dclpose.core.mesh import triangle_areas  # noqa: E402
from dclpose.core.rotations import axis_angle_to_matrix, random_rotations  # noqa: E402
from dclpose.runtime.sessions import cpu_summary  # noqa: E402

K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
W, H = 640, 480


def _pin_threads():
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return None
    return threadpool_limits(1)


def _oriented_face_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    n = np.cross(b - a, c - a)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    return -n if np.einsum("ij,ij->", a, np.cross(b, c)) < 0 else n


def synthetic_view(v, f, R, t, rng, n_dense=120_000, noise_m=0.001, outliers=0.0):
    """Returns the visible camera-frame points (metres) of the mesh at pose (R, t), one per pixel."""
    areas = triangle_areas(v, f)
    face = np.minimum(np.searchsorted(np.cumsum(areas) / areas.sum(), rng.random(n_dense)), len(f) - 1)
    r1, r2 = np.sqrt(rng.random(n_dense)), rng.random(n_dense)
    bary = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], 1)
    pts = np.einsum("nk,nkd->nd", bary, v[f[face]]) @ R.T + t
    nrm = _oriented_face_normals(v, f)[face] @ R.T
    front = np.einsum("ij,ij->i", nrm, pts) < 0
    pts = pts[front]
    u = np.rint(K[0, 0] * pts[:, 0] / pts[:, 2] + K[0, 2]).astype(np.int64)
    w = np.rint(K[1, 1] * pts[:, 1] / pts[:, 2] + K[1, 2]).astype(np.int64)
    pix = w * W + u
    order = np.lexsort((pts[:, 2], pix))
    first = np.ones(len(order), bool)
    first[1:] = pix[order][1:] != pix[order][:-1]
    vis = pts[order[first]]
    vis = vis + (vis / np.linalg.norm(vis, axis=1, keepdims=True)) * rng.normal(0, noise_m, (len(vis), 1))
    n_out = int(round(outliers / max(1e-9, 1 - outliers) * len(vis)))
    if n_out:
        z_bg = vis[:, 2].max() + 0.03
        x_lo, x_hi = vis[:, 0].min() / vis[:, 2].min(), vis[:, 0].max() / vis[:, 2].min()
        y_lo, y_hi = vis[:, 1].min() / vis[:, 2].min(), vis[:, 1].max() / vis[:, 2].min()
        band = 0.25 * (x_hi - x_lo)  # a band on the left of the silhouette, in normalised image units
        xs = rng.uniform(x_lo - band, x_lo + 0.3 * band, n_out)
        ys = rng.uniform(y_lo, y_hi, n_out)
        vis = np.vstack([vis, np.stack([xs * z_bg, ys * z_bg, np.full(n_out, z_bg)], 1)])
    return vis


def symmetric_errors(R, t, R_gt, t_gt, syms_R, syms_t):
    """(translation error mm, rotation error deg), the smallest over the symmetry transforms."""
    best = (np.inf, np.inf)
    for S, s in zip(syms_R, syms_t):
        Rg, tg = R_gt @ S, R_gt @ s + t_gt
        te = float(np.linalg.norm(t - tg)) * 1e3
        re = float(np.degrees(np.arccos(np.clip((np.trace(R.T @ Rg) - 1) / 2, -1, 1))))
        if te + re < sum(best):
            best = (te, re)
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--models",
        type=Path,
        default=ROOT / "artifacts" / "demo" / "models",
        help="BOP models folder (models_info.json + obj_XXXXXX.ply in mm)",
    )
    ap.add_argument("--objects", type=int, nargs="*", default=None, help="object ids (default: all)")
    ap.add_argument("--points", type=int, nargs="+", default=[512, 1000, 1500])
    ap.add_argument("--iters", type=int, nargs="+", default=[5, 10, 15])
    ap.add_argument("--views", type=int, default=4, help="synthetic views per object")
    ap.add_argument("--reps", type=int, default=5, help="timed calls per view and setting")
    ap.add_argument("--noise-mm", type=float, default=1.0)
    ap.add_argument("--outliers", type=float, default=0.15, help="fraction of bled-in background points")
    ap.add_argument("--perturb-mm", type=float, default=5.0)
    ap.add_argument("--perturb-deg", type=float, default=5.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="2 objects, 1 view, 1 rep")
    args = ap.parse_args(argv)
    if args.quick:
        args.objects = args.objects or [1, 5]
        args.views, args.reps, args.points, args.iters = 1, 1, [512], [10]
    limits = _pin_threads()
    infos = read_models_info(args.models / "models_info.json")
    ids = args.objects or sorted(infos)
    rng = np.random.default_rng(args.seed)
    print(
        f"{cpu_summary()}; load average {os.getloadavg()[0]:.2f}; BLAS threads pinned to 1"
        f"{' (threadpoolctl)' if limits is not None else ' (environment)'}\n"
    )

    rows_build, rows_time = [], {}
    for oid in ids:
        info = infos[oid]
        mesh = load_mesh_m(model_path(args.models, oid))
        model = build_icp_model(mesh.vertices, mesh.faces, info.diameter_m)
        c0 = time.process_time()
        build_icp_model(mesh.vertices, mesh.faces, info.diameter_m)  # again, for its CPU time
        rows_build.append(
            (
                oid,
                info.diameter_m * 1e3,
                len(model.points),
                model.grid.shape,
                model.voxel * 1e3,
                model.nbytes / 1e6,
                model.build_s * 1e3,
                (time.process_time() - c0) * 1e3,
            )
        )
        syms_R, syms_t = (
            info.symmetry_transformations(np.deg2rad(1.0)) if info.is_symmetric else (np.eye(3)[None], np.zeros((1, 3)))
        )
        for _ in range(args.views):
            R_gt = random_rotations(1, rng)[0]
            t_gt = np.array([rng.uniform(-0.08, 0.08), rng.uniform(-0.06, 0.06), rng.uniform(0.45, 0.8)])
            view = synthetic_view(
                mesh.vertices, mesh.faces, R_gt, t_gt, rng, noise_m=args.noise_mm / 1e3, outliers=args.outliers
            )
            axis = rng.normal(size=3)
            dR = axis_angle_to_matrix(axis / np.linalg.norm(axis) * np.deg2rad(args.perturb_deg))
            dt = rng.normal(size=3)
            R0, t0 = dR @ R_gt, t_gt + dt / np.linalg.norm(dt) * args.perturb_mm / 1e3
            for n in args.points:
                pts = view[rng.choice(len(view), n, replace=len(view) < n)]
                for it in args.iters:
                    params = IcpParams(max_iterations=it)
                    times, cpu = [], []
                    for _ in range(args.reps):
                        c_s, t_s = time.process_time(), time.perf_counter()
                        res = refine_pose(model, pts, R0, t0, params)
                        times.append(time.perf_counter() - t_s)
                        cpu.append(time.process_time() - c_s)
                    te, re = symmetric_errors(res.R, res.t, R_gt, t_gt, syms_R, syms_t)
                    te0, re0 = symmetric_errors(R0, t0, R_gt, t_gt, syms_R, syms_t)
                    rows_time.setdefault((n, it), []).append(
                        (
                            statistics.median(times) * 1e3,
                            res.iterations,
                            te,
                            re,
                            te0,
                            re0,
                            statistics.median(cpu) * 1e3,
                            min(times) * 1e3,
                            res.applied,
                        )
                    )

    print("## Build, once per object\n")
    print(
        "| object | diameter (mm) | model points | grid | voxel (mm) | size (MB) | build wall (ms) | build CPU (ms) |"
    )
    print("|---:|---:|---:|---|---:|---:|---:|---:|")
    for oid, d, m, g, vox, mb, ms, cpu in rows_build:
        print(f"| {oid} | {d:.0f} | {m} | {'x'.join(map(str, g))} | {vox:.2f} | {mb:.2f} | {ms:.0f} | {cpu:.0f} |")
    print(
        f"| median | | | | | | {statistics.median(r[-2] for r in rows_build):.0f} | "
        f"{statistics.median(r[-1] for r in rows_build):.0f} |\n"
    )
    print(
        f"## refine_pose per object ({len(ids)} objects x {args.views} views, {args.reps} reps; noise "
        f"{args.noise_mm:g} mm, {100 * args.outliers:.0f} % outliers, start {args.perturb_mm:g} mm / "
        f"{args.perturb_deg:g} deg off)\n"
    )
    print(
        "| points | max iterations | CPU ms (median) | wall ms (median) | wall ms (best) | wall ms (p90) | "
        "mean iterations | applied | TE after (mm, mean) | RE after (deg, mean) | TE before | RE before |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for (n, it), rs in sorted(rows_time.items()):
        a = np.array([r[:8] for r in rs], float)
        applied = np.mean([r[8] for r in rs]) * 100
        print(
            f"| {n} | {it} | {np.median(a[:, 6]):.2f} | {np.median(a[:, 0]):.2f} | {np.median(a[:, 7]):.2f} | "
            f"{np.quantile(a[:, 0], 0.9):.2f} | {a[:, 1].mean():.1f} | {applied:.0f} % | {a[:, 2].mean():.2f} | "
            f"{a[:, 3].mean():.2f} | {a[:, 4].mean():.2f} | {a[:, 5].mean():.2f} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
