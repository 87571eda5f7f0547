"""Classical baseline: open3d FPFH features + RANSAC global registration + point-to-plane ICP.

What a user would try before a learned model: register each object's CAD model to the observed
points of its masked depth crop, then score the poses with the metric code and table layout of
``python -m dclpose.model.evaluate`` (same split, same targets, same visibility filter, same ``summarize`` /
``format_markdown``), so the two tables line up row by row.

Usage:
    .venv/bin/pip install -e '.[baseline]'
    nice -n 10 .venv/bin/python bench/classical_baseline.py --data data/demo --split test \\
        --threads 1 --out runs/baseline_test
    .venv/bin/python bench/classical_baseline.py --data data/demo --split val --max-samples 40 \\
        --out runs/baseline_val40          # a quick run on an evenly spaced subset

Requirements: the ``baseline`` extra (open3d-cpu; the same library as the ``open3d`` wheel without
its CUDA build, 105 MB instead of 401 MB). open3d's shared library links libusb, so on Debian /
Ubuntu its import fails until ``apt-get update && apt-get install -y libusb-1.0-0``.

Targets: ``model.crops.load_or_build_crops(data, split, min_visib_fract=0.1)``, the crops (and
their order) that ``python -m dclpose.model.evaluate`` scores (936 on data/demo test); ``--max-samples``
takes the same evenly spaced subset as the model's evaluation. A cache on disk is only read when
its key matches; otherwise the crops are cached under ``--out`` so no shared cache is rewritten.

Observed points: ``dclpose.core.preprocess.preprocess_crop`` (the network's back-projection and
depth-outlier filter) with the sample size set to the mask's pixel count, then de-duplicated by
pixel: every valid masked pixel, not the network's 512-point subsample, because FPFH and ICP
gain from the full density and the voxel grid below sets the working resolution anyway.
``--n-obs 512`` feeds exactly the network's 512 points instead (same seed as its evaluation).

Model points: the BOP mesh (metres) sampled uniformly with its triangle normals (every demo mesh
has a positive signed volume, so these point outwards; observed normals are estimated and turned
towards the camera), once per object, like the network's per-object feature cache.

Per target (all inside the timed section):
    1. voxel-downsample the observed points (voxel v = --voxel-fraction x diameter, or
       --voxel-size mm), estimate normals (radius 2 v), FPFH (radius 5 v); the model's
       downsampled cloud and FPFH are computed once per object, outside the timing.
    2. RANSAC on FPFH matches (3-point samples, edge-length 0.9 and distance checkers,
       inlier distance 1.5 v, --ransac-iterations, confidence 0.999), registering the
       observed points onto the model (--direction obs-to-model, the default: every observed
       point has a true counterpart on the complete model, not so the other way round).
    3. point-to-plane ICP (against the model's exact mesh normals in obs-to-model) on clouds
       downsampled at v / 2, correspondence distance v, up to 50 iterations.
    4. invert to the object -> camera pose, X_cam = R X_obj + t (``pose_from_transform``).
RANSAC is random: open3d's generator is seeded per target with (--seed, target index), so a
target's pose does not depend on which subset it runs in (checked: a 40-target subset gave the
full run's poses exactly). That holds at one thread; open3d's RANSAC draws per thread, so other
thread counts give other (equally valid) draws: compare runs at equal --threads.

Timing: wall time of steps 1-4 per target (milliseconds; median and mean per object), with
open3d limited to --threads threads (``open3d.utility.set_max_threads`` and OMP_NUM_THREADS).
The model evaluation's ``time`` excludes the numpy preprocessing too. Run it on an idle machine:
numbers taken beside another job are only an upper bound.

Outputs in --out: metrics.md (the model evaluation's tables plus a timing table), metrics.json
(numbers, settings, per-target rows), results.csv (BOP format; score = ICP fitness, the fraction
of observed points within the correspondence distance; time = the image's summed target times).

Tuning (val split only, all 422 targets, one run per setting; table in bench/README.md): voxel
fraction 0.025 / 0.03 / 0.035 / 0.04 / 0.05 gave ADD(-S) < 0.1 d 87.6 / 90.0 / 90.7 / 84.3 / 80.2 %;
0.035 is the default (best, and cheaper than finer grids). obs-to-model beat model-to-obs (84.3
against 83.6 % at 0.04, with half the time); ICP distance 0.5 / 1 / 2 v and RANSAC confidence
0.9999 changed the result by less than another seed does (88.97 against 90.73 % at 0.035);
1,000,000 RANSAC iterations instead of 100,000 changed nothing (40 targets; the confidence
criterion stops it first); the network's 512 points instead of all (--n-obs 512) lost 6 points
(84.3 against 90.0 % at 0.03).
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import platform
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


DIRECTIONS = ("obs-to-model", "model-to-obs")


def _o3d():
    """open3d, imported on first use (after the thread count is set)."""
    import open3d

    return open3d


@dataclass(frozen=True)
class BaselineParams:
    """Registration settings; lengths are multiples of the voxel size v unless named _m / _mm."""

    voxel_fraction: float = 0.035  # v = voxel_fraction x object diameter (tuned on val) ...
    voxel_mm: float | None = None  # ... unless an absolute voxel size is given (mm)
    normal_radius: float = 2.0  # normal estimation radius, x v
    normal_max_nn: int = 30
    fpfh_radius: float = 5.0  # FPFH radius, x v
    fpfh_max_nn: int = 100
    ransac_distance: float = 1.5  # RANSAC inlier distance, x v
    ransac_n: int = 3
    ransac_iterations: int = 100_000
    ransac_confidence: float = 0.999
    edge_length: float = 0.9  # RANSAC edge-length checker similarity
    mutual_filter: bool = False
    icp_voxel: float = 0.5  # ICP clouds downsampled at this x v
    icp_distance: float = 1.0  # ICP correspondence distance, x v
    icp_iterations: int = 50
    direction: str = "obs-to-model"  # which cloud RANSAC and ICP move
    model_samples: int = 30_000  # dense uniform surface sample of the mesh

    def voxel_m(self, diameter_m: float) -> float:
        """Returns the voxel size in metres for an object of this diameter."""
        return self.voxel_mm / 1000.0 if self.voxel_mm else self.voxel_fraction * diameter_m


def pose_from_transform(T: np.ndarray, source: str = "model") -> tuple[np.ndarray, np.ndarray]:
    """Returns (R (3, 3), t_m (3,)), object -> camera, from open3d's 4 x 4 registration result.

    open3d's result maps the *source* cloud onto the target: p_target = T[:3, :3] p_source +
    T[:3, 3]. With source="model" (model points onto the observed, camera-frame points) that is
    the pose itself; with source="observed" it maps camera to object, and is inverted here.
    Units are those of the clouds (metres here).
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T must have shape (4, 4), got {T.shape}")
    R, t = T[:3, :3], T[:3, 3]
    if source == "model":
        return R.copy(), t.copy()
    if source == "observed":
        return R.T.copy(), -R.T @ t
    raise ValueError(f"source must be 'model' or 'observed', got {source!r}")


def transform_from_pose(R: np.ndarray, t_m: np.ndarray) -> np.ndarray:
    """Returns the 4 x 4 homogeneous transform of X -> R X + t."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, np.asarray(t_m, np.float64).reshape(3)
    return T


def point_cloud(points_m: np.ndarray, normals: np.ndarray | None = None):
    """Returns an open3d PointCloud of (N, 3) points (and unit normals, if given)."""
    o3d = _o3d()
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points_m, np.float64)))
    if normals is not None:
        pc.normals = o3d.utility.Vector3dVector(np.asarray(normals, np.float64))
    return pc


def _unit_normals(pc) -> None:
    n = np.asarray(pc.normals)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    pc.normals = _o3d().utility.Vector3dVector(n / np.maximum(norm, 1e-12))


def fpfh(pc, voxel_m: float, p: BaselineParams):
    """Returns the FPFH features of a cloud that has normals."""
    reg = _o3d().pipelines.registration
    return reg.compute_fpfh_feature(
        pc, _o3d().geometry.KDTreeSearchParamHybrid(radius=p.fpfh_radius * voxel_m, max_nn=p.fpfh_max_nn)
    )


@dataclass
class ModelCloud:
    """One object's clouds for registration (object frame, metres), computed once per object."""

    down: object  # open3d PointCloud at voxel v, with normals
    features: object  # its FPFH
    fine: object  # PointCloud at v x icp_voxel, with normals (ICP)
    voxel_m: float
    seconds: float  # time it took to build (not part of the per-target time)


def model_cloud_from_mesh(
    vertices_m: np.ndarray, faces: np.ndarray, diameter_m: float, p: BaselineParams, seed: int = 0
) -> ModelCloud:
    """Returns a model's downsampled clouds with outward triangle normals and FPFH features."""
    o3d = _o3d()
    t0 = time.perf_counter()
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(vertices_m, np.float64)),
        o3d.utility.Vector3iVector(np.asarray(faces, np.int32)),
    )
    o3d.utility.random.seed(int(seed))
    dense = mesh.sample_points_uniformly(number_of_points=p.model_samples, use_triangle_normal=True)
    v = p.voxel_m(diameter_m)
    down, fine = dense.voxel_down_sample(v), dense.voxel_down_sample(v * p.icp_voxel)
    for pc in (down, fine):
        _unit_normals(pc)
    return ModelCloud(down, fpfh(down, v, p), fine, v, time.perf_counter() - t0)


def observed_clouds(points_cam_m: np.ndarray, voxel_m: float, p: BaselineParams):
    """Returns (down, features, fine): the observed points at v with normals and FPFH, and at v / 2."""
    o3d = _o3d()
    pc = point_cloud(points_cam_m)
    out = []
    for v in (voxel_m, voxel_m * p.icp_voxel):
        d = pc.voxel_down_sample(v)
        d.estimate_normals(
            o3d.geometry.KDTreeSearchParamHybrid(radius=p.normal_radius * voxel_m, max_nn=p.normal_max_nn)
        )
        d.orient_normals_towards_camera_location(np.zeros(3))
        out.append(d)
    return out[0], fpfh(out[0], voxel_m, p), out[1]


def register(model: ModelCloud, points_cam_m: np.ndarray, p: BaselineParams) -> dict:
    """Returns the object -> camera pose of the observed points by FPFH + RANSAC + point-to-plane ICP.

    Keys: R (3, 3), t_m (3,), fitness (ICP inlier fraction of the moved cloud), rmse_m,
    ransac_fitness, ms (wall time of the whole call) and ms_features / ms_ransac / ms_icp.
    """
    o3d = _o3d()
    reg = o3d.pipelines.registration
    t0 = time.perf_counter()
    v = model.voxel_m
    obs_down, obs_feat, obs_fine = observed_clouds(points_cam_m, v, p)
    t1 = time.perf_counter()
    if p.direction == "obs-to-model":
        src, dst, src_f, dst_f, src_fine, dst_fine, source = (
            obs_down,
            model.down,
            obs_feat,
            model.features,
            obs_fine,
            model.fine,
            "observed",
        )
    elif p.direction == "model-to-obs":
        src, dst, src_f, dst_f, src_fine, dst_fine, source = (
            model.down,
            obs_down,
            model.features,
            obs_feat,
            model.fine,
            obs_fine,
            "model",
        )
    else:
        raise ValueError(f"direction must be one of {DIRECTIONS}, got {p.direction!r}")
    dist = p.ransac_distance * v
    ransac = reg.registration_ransac_based_on_feature_matching(
        src,
        dst,
        src_f,
        dst_f,
        p.mutual_filter,
        dist,
        reg.TransformationEstimationPointToPoint(False),
        p.ransac_n,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(p.edge_length), reg.CorrespondenceCheckerBasedOnDistance(dist)],
        reg.RANSACConvergenceCriteria(p.ransac_iterations, p.ransac_confidence),
    )
    init = np.asarray(ransac.transformation)
    if ransac.fitness == 0.0:  # no hypothesis passed: start ICP from the centroids, unrotated
        shift = dst.get_center() - src.get_center()
        init = transform_from_pose(np.eye(3), shift)
    t2 = time.perf_counter()
    icp = reg.registration_icp(
        src_fine,
        dst_fine,
        p.icp_distance * v,
        init,
        reg.TransformationEstimationPointToPlane(),
        reg.ICPConvergenceCriteria(max_iteration=p.icp_iterations),
    )
    T = np.asarray(icp.transformation) if icp.fitness > 0 else init
    R, t = pose_from_transform(T, source)
    t3 = time.perf_counter()
    return {
        "R": R,
        "t_m": t,
        "fitness": float(icp.fitness),
        "rmse_m": float(icp.inlier_rmse),
        "ransac_fitness": float(ransac.fitness),
        "ms": 1000 * (t3 - t0),
        "ms_features": 1000 * (t1 - t0),
        "ms_ransac": 1000 * (t2 - t1),
        "ms_icp": 1000 * (t3 - t2),
    }


def observed_points(crop, diameter_m: float, index: int, n_obs: int = 0, eval_seed: int = 123) -> np.ndarray:
    """Returns the target's observed camera-frame points (metres) through ``preprocess_crop``.

    n_obs = 0: every valid masked pixel that survives the outlier filter (the sample is as large
    as the mask, then de-duplicated by pixel). n_obs > 0: the network evaluation's own sample
    (``dclpose.model.dataset.PoseDataset`` with seed 123, epoch 0, no augmentation).
    """
    if n_obs > 0:
        seed = int(np.random.default_rng([eval_seed, 0, index]).integers(2**31))
        return crop.observe(diameter_m, n_obs, seed=seed).points_cam_m
    obs = crop.observe(diameter_m, int(np.count_nonzero(crop.mask_visib)))
    _, first = np.unique(obs.pixels_vu[:, 0] * crop.mask_visib.shape[1] + obs.pixels_vu[:, 1], return_index=True)
    return obs.points_cam_m[np.sort(first)]


def load_crops(data: Path, split: str, min_visib_fract: float, out: Path) -> list:
    """Returns the split's crops exactly as ``python -m dclpose.model.evaluate`` loads them.

    Reads ``<data>/<split>/crops_cache.pkl`` when its key is the one the evaluation uses;
    otherwise builds them and caches under ``out`` rather than overwriting a shared cache.
    """
    from dclpose.model.crops import CACHE_VERSION, load_or_build_crops

    shared = data / split / "crops_cache.pkl"
    key = {"version": CACHE_VERSION, "min_visib_fract": min_visib_fract}
    if shared.is_file():
        with open(shared, "rb") as f:
            if pickle.load(f).get("key") == key:
                return load_or_build_crops(data, split, min_visib_fract=min_visib_fract)
    cache_dir = out / f"crops_{split}"
    cache_dir.mkdir(parents=True, exist_ok=True)
    return load_or_build_crops(data, split, cache_dir=cache_dir, min_visib_fract=min_visib_fract)


def timing_rows(preds: list[dict]) -> list[dict]:
    """Returns per-object and 'all targets' rows of the per-target time (ms)."""

    def row(name, ms):
        ms = np.asarray(ms)
        return {
            "obj_id": name,
            "n": len(ms),
            "median_ms": float(np.median(ms)),
            "mean_ms": float(ms.mean()),
            "p90_ms": float(np.percentile(ms, 90)),
            "max_ms": float(ms.max()),
        }

    by_obj: dict = {}
    for p in preds:
        by_obj.setdefault(p["obj_id"], []).append(p["ms"])
    rows = [row(k, by_obj[k]) for k in sorted(by_obj)]
    rows.append(row("all targets", [p["ms"] for p in preds]))
    return rows


def timing_markdown(rows: list[dict]) -> str:
    lines = ["| object | n | median (ms) | mean (ms) | p90 (ms) | max (ms) |", "|---|---:|---:|---:|---:|---:|"]
    lines += [
        f"| {r['obj_id']} | {r['n']} | {r['median_ms']:.1f} | {r['mean_ms']:.1f} | {r['p90_ms']:.1f} | "
        f"{r['max_ms']:.1f} |"
        for r in rows
    ]
    return "\n".join(lines)


def run_baseline(
    data: Path,
    split: str,
    out: Path,
    p: BaselineParams,
    max_samples: int | None = None,
    seed: int = 0,
    n_obs: int = 0,
    min_visib_fract: float = 0.1,
    metric_points: int = 512,
    progress: bool = True,
) -> tuple[dict, list, list]:
    """Returns (summary, records, predictions) of the baseline over a split's targets."""
    from tqdm import tqdm

    from dclpose.core.bop.models import load_model
    from dclpose.core.evaluation import pose_error_record
    from dclpose.core.metrics import summarize
    from dclpose.core.objects import load_object_models
    from dclpose.model.evaluate import visibility_breakdown

    o3d = _o3d()
    objects = load_object_models(data / "models", metric_points, seed=0)  # the evaluation's metric points
    crops = [c for c in load_crops(data, split, min_visib_fract, out) if c.obj_id in objects]
    indices = (
        range(len(crops))
        if max_samples is None
        else np.linspace(0, len(crops) - 1, min(max_samples, len(crops))).astype(int)
    )
    models = {}
    for oid in sorted({crops[i].obj_id for i in indices}):
        mesh = load_model(data / "models", oid)
        models[oid] = model_cloud_from_mesh(mesh.vertices, mesh.faces, objects[oid].diameter_m, p, seed)
    records, preds = [], []
    bar = tqdm(list(indices), desc=f"FPFH+RANSAC+ICP {split}", unit="target", disable=not progress)
    n_ok = 0
    for idx in bar:
        idx = int(idx)
        crop = crops[idx]
        obj = objects[crop.obj_id]
        points = observed_points(crop, obj.diameter_m, idx, n_obs)
        o3d.utility.random.seed(int(np.random.default_rng([seed, idx]).integers(2**31)))
        res = register(models[crop.obj_id], points, p)
        rec = pose_error_record(res["R"], res["t_m"], crop.R, crop.t_m, obj, crop.visib_fract, crop.K, crop.image_wh[0])
        records.append(rec)
        n_ok += rec.add_or_adds_m < 0.1 * rec.diameter_m
        bar.set_postfix_str(f"ADD(-S)<0.1d {100 * n_ok / len(records):.1f}%  {res['ms']:.0f} ms")
        preds.append(
            {
                "index": idx,
                "scene_id": crop.scene_id,
                "im_id": crop.im_id,
                "gt_idx": crop.gt_idx,
                "obj_id": crop.obj_id,
                "R": res["R"],
                "t_m": res["t_m"],
                "score": res["fitness"],
                "time_s": res["ms"] / 1000.0,
                "n_points": len(points),
                **{
                    k: res[k]
                    for k in ("ms", "ms_features", "ms_ransac", "ms_icp", "fitness", "rmse_m", "ransac_fitness")
                },
                "adds_mm": 1000 * rec.adds_m,
                "add_s_mm": 1000 * rec.add_or_adds_m,
                "re_deg": rec.re_deg,
                "te_mm": 1000 * rec.te_m,
                "visib_fract": crop.visib_fract,
            }
        )
    table = summarize(records)
    summary = {
        "method": "open3d FPFH + RANSAC + point-to-plane ICP",
        "data": str(data),
        "split": split,
        "n_targets": len(records),
        "n_split_targets": len(crops),
        "max_samples": max_samples,
        "seed": seed,
        "threads": o3d.utility.get_max_threads(),
        "open3d": o3d.__version__,
        "n_obs": n_obs or "all",
        "params": asdict(p),
        "voxel_mm": {oid: 1000 * m.voxel_m for oid, m in models.items()},
        "model_prep_ms": {oid: 1000 * m.seconds for oid, m in models.items()},
        "symmetric": {oid: o.symmetric for oid, o in objects.items()},
        "metric_points": metric_points,
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "loadavg": os.getloadavg(),
            "nice": os.nice(0),
        },
        "ransac_failures": sum(p_["ransac_fitness"] == 0 for p_ in preds),
        "mean": table.mean,
        "per_object": table.rows,
        "by_visibility": visibility_breakdown(records),
        "timing": timing_rows(preds),
    }
    return summary, records, preds


def write_outputs(out: Path, summary: dict, records: list, preds: list, command: str) -> None:
    from dclpose.core.bop.results import write_results_csv
    from dclpose.core.metrics import summarize
    from dclpose.model.evaluate import bop_results, tables_markdown

    out.mkdir(parents=True, exist_ok=True)
    table = summarize(records)
    p = summary["params"]
    voxel = (
        f"{p['voxel_mm']} mm"
        if p["voxel_mm"]
        else f"{p['voxel_fraction']} x diameter ({', '.join(f'{v:.1f}' for v in summary['voxel_mm'].values())} mm)"
    )
    md = [
        f"# {summary['method']} on `{summary['split']}` ({summary['n_targets']} targets)",
        "",
        f"`{command}`",
        "",
        f"open3d {summary['open3d']}, {summary['threads']} thread(s); voxel {voxel}; RANSAC "
        f"{p['ransac_iterations']} iterations max (confidence {p['ransac_confidence']}); direction "
        f"{p['direction']}; observed points: {summary['n_obs']}; RANSAC found no hypothesis on "
        f"{summary['ransac_failures']} targets; load average at the end "
        f"{', '.join(f'{x:.2f}' for x in summary['machine']['loadavg'])}.",
        "",
        *tables_markdown(table, summary["by_visibility"]),
        f"## Time per target (FPFH + RANSAC + ICP, {summary['threads']} thread(s), wall clock)",
        "",
        timing_markdown(summary["timing"]),
        "",
    ]
    (out / "metrics.md").write_text("\n".join(md))
    summary = {
        **summary,
        "command": command,
        "targets": [{k: v for k, v in pr.items() if k not in ("R", "t_m")} for pr in preds],
    }
    (out / "metrics.json").write_text(json.dumps(summary, indent=2, default=float))
    write_results_csv(out / "results.csv", bop_results(preds))


def main(argv: list[str] | None = None) -> None:
    d = BaselineParams()
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    ap.add_argument("--data", type=Path, default=Path("data/demo"), help="BOP dataset root")
    ap.add_argument("--split", default="test")
    ap.add_argument("--out", type=Path, required=True, help="folder for metrics.md/json and results.csv")
    ap.add_argument("--max-samples", type=int, default=None, help="an evenly spaced subset of the targets")
    ap.add_argument("--min-visib-fract", type=float, default=0.1, help="as model.evaluate")
    ap.add_argument(
        "--voxel-size",
        type=float,
        default=None,
        help="voxel size in mm for every object; unset: --voxel-fraction x diameter",
    )
    ap.add_argument("--voxel-fraction", type=float, default=d.voxel_fraction, help="voxel size / object diameter")
    ap.add_argument("--ransac-iterations", type=int, default=d.ransac_iterations)
    ap.add_argument("--ransac-confidence", type=float, default=d.ransac_confidence)
    ap.add_argument("--mutual-filter", action="store_true", help="keep only mutual FPFH nearest neighbours")
    ap.add_argument(
        "--direction", choices=DIRECTIONS, default=d.direction, help="which cloud RANSAC and ICP move onto the other"
    )
    ap.add_argument("--icp-distance", type=float, default=d.icp_distance, help="ICP correspondence distance, x voxel")
    ap.add_argument("--icp-iterations", type=int, default=d.icp_iterations)
    ap.add_argument(
        "--n-obs",
        type=int,
        default=0,
        help="0: every valid masked pixel; N: the network evaluation's own N-point sample",
    )
    ap.add_argument(
        "--metric-points",
        type=int,
        default=512,
        help="model points for ADD/ADD-S (the demo model's N_Y, as its evaluation uses)",
    )
    ap.add_argument("--threads", type=int, default=1, help="open3d threads (the timed part)")
    ap.add_argument("--seed", type=int, default=0, help="seeds open3d's RNG (per target, with its index)")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    os.environ["OMP_NUM_THREADS"] = str(args.threads)  # before open3d loads its OpenMP runtime
    o3d = _o3d()
    o3d.utility.set_max_threads(args.threads)
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    p = BaselineParams(
        voxel_fraction=args.voxel_fraction,
        voxel_mm=args.voxel_size,
        ransac_iterations=args.ransac_iterations,
        ransac_confidence=args.ransac_confidence,
        mutual_filter=args.mutual_filter,
        direction=args.direction,
        icp_distance=args.icp_distance,
        icp_iterations=args.icp_iterations,
    )
    command = " ".join(["python", "bench/classical_baseline.py", *(sys.argv[1:] if argv is None else argv)])
    summary, records, preds = run_baseline(
        args.data,
        args.split,
        args.out,
        p,
        args.max_samples,
        args.seed,
        args.n_obs,
        args.min_visib_fract,
        args.metric_points,
        not args.no_progress,
    )
    write_outputs(args.out, summary, records, preds, command)
    print((args.out / "metrics.md").read_text())


if __name__ == "__main__":
    main()
