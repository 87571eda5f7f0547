"""What the rotation search after the ICP (``dclpose.core.hypotheses``, ``POSE_HYPOTHESES``) gains:
the same artefacts on the same splits with the search off / auto / always, side by side.

Usage:
    python bench/hypotheses_ab.py --artifacts runs/own4c/artifacts --data runs/own4c/data \\
        --splits test test_noisy test_masks test_cam --new-objects 9,10,11,12 [--unseen] \\
        [--modes off auto] [--threads 2] [--json out.json] \\
        [--fit 0.95] [--min-gain 0.05] [--seeds 144] [--refine 48] [--coarse 64:5] \\
        [--final 2] [--final-unseen 4]   # the service's defaults

Each (split, mode) is ``dclpose.model.evaluate.evaluate_checkpoint(..., icp=True, hypotheses=mode)``:
the served path (the exported graph on its cached features, the ICP, the search) scored with the
evaluation's metrics. ``--new-objects`` splits the mean over objects into those ids and the others
(the report of ``dclpose objects train`` does the same); ``--unseen`` searches the new objects as
the service searches an onboarded object (more poses verified), for artefacts whose network was never
trained on them (a run's ``artifacts_init``). Prints ADD(-S) < 0.1 d (%, mean over objects) per
group, the share of targets searched and answered differently, and the search's CPU per target.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def _ids(text: str) -> frozenset[int]:
    return frozenset(int(x) for x in text.split(",") if x.strip())


def _group_means(summary: dict, new: frozenset[int]) -> tuple[float | None, float | None]:
    rows = summary.get("per_object", [])
    a = [float(r["add_s_lt_0_1d"]) for r in rows if int(r["obj_id"]) in new]
    b = [float(r["add_s_lt_0_1d"]) for r in rows if int(r["obj_id"]) not in new]
    return (float(np.mean(a)) if a else None, float(np.mean(b)) if b else None)


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.1f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--artifacts", type=Path, required=True)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--splits", nargs="+", default=["test"])
    ap.add_argument("--modes", nargs="+", default=["off", "auto"], choices=("off", "auto", "always"))
    ap.add_argument("--new-objects", default="", help="comma-separated ids reported apart (e.g. 9,10,11,12)")
    ap.add_argument("--unseen", action="store_true", help="search the new objects as onboarded ones")
    ap.add_argument("--threads", type=int, default=2, help="onnxruntime threads")
    ap.add_argument("--fit", type=float, default=0.95, help="auto searches below this fit score")
    ap.add_argument(
        "--fit-refined",
        type=float,
        default=None,
        help="the bar for a trained object's ICP-refined pose (POSE_HYPOTHESIS_FIT_REFINED; "
        "default --fit, the rule before 2026-12-24)",
    )
    ap.add_argument("--min-gain", type=float, default=0.05, help="fit a refined seed must gain to be answered")
    ap.add_argument("--seeds", type=int, default=144, help="rotations spread over SO(3) about the network's pose")
    ap.add_argument("--refine", type=int, default=48, help="best-ranked seeds refined (coarse)")
    ap.add_argument(
        "--coarse", default="64:5", help="POINTS:ITERATIONS of the coarse refinement (0:1: none, on all points)"
    )
    ap.add_argument("--final", type=int, default=2, help="coarse poses refined on all points, trained objects")
    ap.add_argument("--final-unseen", type=int, default=4, help="the same, onboarded (--unseen) objects")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = ap.parse_args(argv)

    from dclpose.core.hypotheses import HypothesisParams, HypothesisPolicy
    from dclpose.model.evaluate import evaluate_checkpoint

    c_points, c_iter = (int(x) for x in args.coarse.split(":"))

    def params(final: int) -> HypothesisParams:
        return HypothesisParams(
            top_k=args.refine, coarse_points=c_points, coarse_iterations=c_iter, final_k=final, min_gain=args.min_gain
        )

    new = _ids(args.new_objects)
    rows = []
    print(
        "| split | search | targets | ADD(-S) < 0.1 d, new (%) | ADD(-S) < 0.1 d, others (%) | searched (%) "
        "| answered differently (%) | search ms / target | wall (s) |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for split in args.splits:
        for mode in args.modes:
            t0 = time.perf_counter()
            summary, _, _ = evaluate_checkpoint(
                None,
                args.data,
                split,
                artifacts=args.artifacts,
                threads=args.threads,
                icp=True,
                min_visib_fract=0.1,
                hypotheses="off"
                if mode == "off"
                else HypothesisPolicy(
                    mode,
                    args.fit,
                    args.seeds,
                    params(args.final),
                    params(args.final_unseen),
                    min_fit_refined=args.fit if args.fit_refined is None else args.fit_refined,
                ),
                unseen_objects=new if args.unseen else frozenset(),
            )
            wall = time.perf_counter() - t0
            a, b = _group_means(summary, new)
            n = int(summary["n_targets"])
            h = summary["icp"].get("hypotheses") or {"searched": 0, "improved": 0, "ms_mean_per_target": 0.0}
            row = {
                "split": split,
                "mode": mode,
                "targets": n,
                "add_s_new": a,
                "add_s_others": b,
                "searched_pct": 100.0 * h["searched"] / n if n else 0.0,
                "improved_pct": 100.0 * h["improved"] / n if n else 0.0,
                "search_ms_per_target": h["ms_mean_per_target"],
                "wall_s": wall,
            }
            rows.append(row)
            print(
                f"| {split} | {mode} | {n} | {_fmt(a)} | {_fmt(b)} | {row['searched_pct']:.1f} | "
                f"{row['improved_pct']:.1f} | {row['search_ms_per_target']:.2f} | {wall:.0f} |",
                flush=True,
            )
    if args.json:
        args.json.write_text(json.dumps({"argv": sys.argv[1:], "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
