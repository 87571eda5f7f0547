"""What kind of error the misses are: of the targets that fail ADD(-S) < 0.1 d, how many are a wrong
rotation (a flip or a turn of tens of degrees) and how many a near miss (the rotation within a few
degrees, the threshold missed by millimetres), per object.

Usage:
    python bench/failure_modes.py --dataset runs/own4c/data --results runs/own4c/eval/after \\
        --splits test test_noisy test_masks test_cam --obj-ids 9 10 11 12

``--results`` is a folder holding ``SPLIT/results.csv`` (what ``dclpose objects train`` writes in its
``eval/before`` and ``eval/after``, or ``dclpose batch`` per split). The scores are
``dclpose.clients.evaluate``'s (bop_toolkit's, symmetry-aware rotation error). Classes of a miss:

- ``rotation >= 30 deg``: the rotation is wrong (for a near-symmetric shape, usually the turn the
  shape almost allows);
- ``rotation 5-30 deg``: a partly found rotation;
- ``near miss``: rotation < 5 deg; the error is the translation or a small rotation on a long object.

Prints per object and split: targets, misses, each class's share of the misses, and the median
rotation error of the misses (deg) and their median ADD(-S) over the threshold (x 0.1 d).

``--run DIR`` (a ``dclpose objects train`` run folder: its data, its ``eval/after`` results, its new
objects, and its ``symmetries_report.json``: every turn the symmetry check tried on each mesh, with
how far it moves the surface) also counts the misses that are one of those turns: the estimate
within 10 deg of the ground truth composed with a turn that moves the surface by at most
``--near-max`` (default 0.1) x the diameter, though the check rejected it. Such a miss is the
shape's near-symmetry, not a failure to learn: with a uniform colour the view barely tells the two
poses apart.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

CLASSES = ("rotation >= 30 deg", "rotation 5-30 deg", "near miss")


def near_turns(report: dict, mesh_name: str, near_max: float) -> list[tuple[np.ndarray, float]]:
    """(rotation (3, 3), surface moved / diameter) of the rejected discrete turns of one mesh within near_max."""
    out = []
    for c in report.get(mesh_name, {}).get("candidates", []):
        if c["kind"] == "discrete" and not c["accepted"] and c["transform_mm"] and c["max_rel_error"] <= near_max:
            out.append((np.asarray(c["transform_mm"], np.float64).reshape(4, 4)[:3, :3], float(c["max_rel_error"])))
    return out


def turn_explains(R_est: np.ndarray, R_gt: np.ndarray, turns, max_deg: float = 10.0) -> float | None:
    """Returns the surface error (/ diameter) of the turn S with R_est within max_deg of R_gt S, else None."""
    from dclpose.core.metrics import rotation_error_deg

    best = None
    for S, rel in turns:
        if rotation_error_deg(R_est, R_gt @ S) <= max_deg and (best is None or rel < best):
            best = rel
    return best


def classify(re_deg: float) -> str:
    if re_deg >= 30.0:
        return CLASSES[0]
    if re_deg >= 5.0:
        return CLASSES[1]
    return CLASSES[2]


def failure_table(records, near: list | None = None) -> list[dict]:
    """Returns one row per object of the records (PoseErrorRecord): misses by class. ``near[i]``: the
    surface error of the near-symmetric turn that explains record i's estimate, or None."""
    rows = []
    near = near if near is not None else [None] * len(records)
    for obj in sorted({r.obj_id for r in records}):
        idx = [i for i, r in enumerate(records) if r.obj_id == obj]
        rs = [records[i] for i in idx]
        err = np.array([(r.adds_m if r.symmetric else r.add_m) / (0.1 * r.diameter_m) for r in rs])
        miss = [r for r, e in zip(rs, err) if e >= 1.0]
        counts = {c: 0 for c in CLASSES}
        for r in miss:
            counts[classify(r.re_deg)] += 1
        turned = sum(1 for i, e in zip(idx, err) if e >= 1.0 and near[i] is not None)
        rows.append(
            {
                "obj_id": obj,
                "n": len(rs),
                "misses": len(miss),
                **{c: counts[c] for c in CLASSES},
                "near_symmetry": turned,
                "miss_re_median_deg": float(np.median([r.re_deg for r in miss])) if miss else None,
                "miss_err_median_x01d": float(np.median(err[err >= 1.0])) if miss else None,
            }
        )
    return rows


def score(dataset: Path, split: str, csv: Path, obj_ids, turns_by_obj: dict):
    """Returns (records, near) of a results CSV: each estimate scored as ``dclpose.clients.evaluate``
    scores it (its target filter and metrics), on images with one instance of its object (the
    ones whose estimate is not ambiguous to match), and the near-symmetric turn that explains it."""
    from dclpose.clients.evaluate import scored_targets, target_filter
    from dclpose.core.bop.results import read_results_csv
    from dclpose.core.bop.scene import BopSplit
    from dclpose.core.evaluation import pose_error_record
    from dclpose.core.objects import load_object_models

    bop = BopSplit(dataset, split)
    targets, _ = scored_targets(bop, None, target_filter(), obj_ids)
    by_key: dict[tuple, list] = {}
    for t in targets:
        by_key.setdefault((t.scene_id, t.im_id, t.obj_id), []).append(t)
    ests = {(r.scene_id, r.im_id, r.obj_id): r for r in read_results_csv(csv)}
    objects = load_object_models(dataset / "models", 512, seed=0, obj_ids=sorted({t.obj_id for t in targets}))
    records, near = [], []
    for key, ts in sorted(by_key.items()):
        e = ests.get(key)
        if len(ts) != 1 or e is None:
            continue
        gt = ts[0].pose
        records.append(
            pose_error_record(e.R, e.t_m, gt.R, gt.t_m, objects[key[2]], K=bop.scene(key[0]).camera(key[1]).K)
        )
        near.append(turn_explains(e.R, gt.R, turns_by_obj.get(key[2], [])))
    return records, near


def markdown(split: str, rows: list[dict]) -> str:
    head = (
        "| split | obj | targets | misses | "
        + " | ".join(CLASSES)
        + " | of the misses, a near-symmetric turn | misses' median RE (deg) | misses' median ADD(-S) / 0.1 d |"
    )
    lines = [head, "|" + "---|" * 4 + "---:|" * (len(CLASSES) + 3)]
    for r in rows:
        share = [f"{r[c]} ({100 * r[c] / r['misses']:.0f} %)" if r["misses"] else "0" for c in CLASSES]
        turned = f"{r['near_symmetry']} ({100 * r['near_symmetry'] / r['misses']:.0f} %)" if r["misses"] else "0"
        re_med = "-" if r["miss_re_median_deg"] is None else f"{r['miss_re_median_deg']:.1f}"
        err_med = "-" if r["miss_err_median_x01d"] is None else f"{r['miss_err_median_x01d']:.2f}"
        lines.append(
            f"| {split} | {r['obj_id']} | {r['n']} | {r['misses']} | "
            + " | ".join(share)
            + f" | {turned} | {re_med} | {err_med} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, help="a `dclpose objects train` run folder (sets the three below)")
    ap.add_argument("--dataset", type=Path, help="BOP dataset root (models/, the splits)")
    ap.add_argument("--results", type=Path, help="folder of SPLIT/results.csv")
    ap.add_argument("--splits", nargs="+", default=["test"])
    ap.add_argument("--obj-ids", type=int, nargs="+", help="only these objects")
    ap.add_argument("--near-max", type=float, default=0.1, help="largest surface error / diameter of a near turn")
    ap.add_argument("--json", type=Path, help="also write the rows as JSON")
    args = ap.parse_args(argv)
    turns: dict[int, list] = {}
    if args.run is not None:
        args.dataset = args.dataset or args.run / "data"
        args.results = args.results or args.run / "eval" / "after"
        meshes = json.loads((args.run / "meshes" / "summary.json").read_text())["objects"]
        args.obj_ids = args.obj_ids or [m["obj_id"] for m in meshes]
        report = json.loads((args.run / "symmetries_report.json").read_text())
        turns = {m["obj_id"]: near_turns(report, m["file"], args.near_max) for m in meshes}
    if args.dataset is None or args.results is None:
        ap.error("pass --run, or --dataset and --results")
    out = {}
    for split in args.splits:
        csv = args.results / split / "results.csv"
        if not csv.is_file():
            ap.error(f"no {csv}")
        records, near = score(args.dataset, split, csv, args.obj_ids, turns)
        out[split] = failure_table(records, near)
    for i, (split, rows) in enumerate(out.items()):
        table = markdown(split, rows)
        print(table if i == 0 else "\n".join(table.splitlines()[2:]))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
