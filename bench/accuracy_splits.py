"""Accuracy on the realistic test splits, one row per (model, stage, split): the issue's headline figures.

Runs ``python -m dclpose.model.evaluate`` (the project's bop_toolkit-exact scoring over the model files'
vertices) for every split given, unless its metrics.json is already there, and prints one table:

    ADD(-S) < 0.1 d, mean over objects        every object (ADD-S for the symmetric ones)
    ADD < 0.1 d, asymmetric objects            mean over the objects without a declared symmetry
    RE median, asymmetric objects              mean over those objects of each object's median, deg
    TE mean                                    mean over objects of each object's mean, mm
    ADD-S AUC, MSSD and MSPD recall            mean over objects

for the network alone (the pose graph with its DCL-Net refinement iterations) and, with --icp,
network + ICP on the same targets (dclpose.core.icp, what the service runs with POSE_ICP=on), followed
by the rotation search where the fit is poor (dclpose.core.hypotheses, POSE_HYPOTHESES=auto, the
served default; ``--hypotheses off`` for ICP alone).

Usage:
    python bench/accuracy_splits.py --artifacts artifacts/demo --data data/demo --out runs/acc_demo \\
        --splits test test_noisy test_masks test_cam --icp [--threads 1]
    python bench/accuracy_splits.py --artifacts artifacts/demo --backend openvino --precision bf16 ...
    python bench/accuracy_splits.py --checkpoint runs/x/best.pt ... --refine-iters 0   # no refiner
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ASYMMETRIC_KEY = "asymmetric_obj_ids"


def asymmetric_ids(data: Path) -> list[int]:
    info = json.loads((data / "models" / "models_info.json").read_text())
    return sorted(
        int(k) for k, v in info.items() if not v.get("symmetries_discrete") and not v.get("symmetries_continuous")
    )


def headline(block: dict, asym: list[int]) -> dict:
    """The headline figures of one evaluation block ({'mean': ..., 'per_object': [...]})."""
    per = {int(r["obj_id"]): r for r in block["per_object"]}
    a = [per[i] for i in asym if i in per]
    return {
        "n": int(block["mean"]["n"]),
        "add_s_01d": float(block["mean"]["add_s_lt_0_1d"]),
        "add_01d_asym": float(np.mean([r["add_s_lt_0_1d"] for r in a])) if a else float("nan"),
        "re_median_asym_deg": float(np.mean([r["re_median_deg"] for r in a])) if a else float("nan"),
        "te_mean_mm": float(block["mean"]["te_mean_mm"]),
        "adds_auc": float(block["mean"]["adds_auc"]),
        "mssd": float(block["mean"]["mssd_recall"]),
        "mspd": float(block["mean"]["mspd_recall"]),
    }


def run_split(args, split: str) -> Path:
    out = args.out / split
    if not (out / "metrics.json").is_file():
        src = ["--checkpoint", str(args.checkpoint)] if args.checkpoint else ["--artifacts", str(args.artifacts)]
        cmd = [
            sys.executable,
            "-m",
            "dclpose.model.evaluate",
            *src,
            "--data",
            str(args.data),
            "--split",
            split,
            "--out",
            str(out),
            "--threads",
            str(args.threads),
        ]
        if args.icp:
            cmd += ["--icp", "--hypotheses", args.hypotheses]
            if args.hypothesis_fit_refined is not None:
                cmd += ["--hypothesis-fit-refined", str(args.hypothesis_fit_refined)]
        if args.refine_iters is not None:
            cmd += ["--refine-iters", str(args.refine_iters)]
        if not args.checkpoint:
            cmd += ["--precision", args.precision, "--backend", args.backend]
        print(" ".join(cmd), file=sys.stderr, flush=True)
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return out / "metrics.json"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", type=Path)
    src.add_argument("--artifacts", type=Path)
    ap.add_argument(
        "--precision", "--variant", dest="precision", default="fp32", help="artefacts' pose graph: fp32, bf16 or int8"
    )
    ap.add_argument("--backend", default="onnxruntime", help="onnxruntime or openvino (artefacts only)")
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--splits", nargs="+", default=["test", "test_noisy", "test_masks", "test_cam"])
    ap.add_argument("--out", type=Path, required=True, help="one model.evaluate folder per split goes here")
    ap.add_argument("--icp", action="store_true", help="also network + ICP (same targets)")
    ap.add_argument(
        "--hypotheses",
        choices=("auto", "always", "off"),
        default="auto",
        help="with --icp: the rotation search after it (POSE_HYPOTHESES; auto, as served)",
    )
    ap.add_argument(
        "--hypothesis-fit-refined",
        type=float,
        default=None,
        help="with --icp: the search's bar for a trained object's ICP-refined pose (POSE_HYPOTHESIS_FIT_REFINED)",
    )
    ap.add_argument("--refine-iters", type=int, default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--label", default=None, help="model name in the table")
    args = ap.parse_args(argv)
    asym = asymmetric_ids(args.data)
    label = args.label or str(args.checkpoint or args.artifacts)
    rows = []
    for split in args.splits:
        m = json.loads(run_split(args, split).read_text())
        if m.get("icp"):
            rows.append((split, "network", headline(m["network_only"], asym)))
            searched = bool((m["icp"].get("hypotheses") or {}).get("mode"))
            rows.append((split, "network + ICP + search" if searched else "network + ICP", headline(m, asym)))
        else:
            rows.append((split, "network", headline(m, asym)))
    print(f"{label}; asymmetric objects: {asym}\n")
    print(
        "| split | stage | targets | ADD(-S) < 0.1 d (%) | ADD < 0.1 d, asym. (%) | RE median, asym. (deg) "
        "| TE mean (mm) | ADD-S AUC | MSSD recall (%) | MSPD recall (%) |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for split, stage, h in rows:
        print(
            f"| {split} | {stage} | {h['n']} | {h['add_s_01d']:.1f} | {h['add_01d_asym']:.1f} | "
            f"{h['re_median_asym_deg']:.2f} | {h['te_mean_mm']:.2f} | {h['adds_auc']:.2f} | {h['mssd']:.1f} | "
            f"{h['mspd']:.1f} |"
        )
    (args.out / "summary.json").write_text(
        json.dumps(
            {"label": label, "asymmetric_obj_ids": asym, "rows": [{"split": s, "stage": st, **h} for s, st, h in rows]},
            indent=2,
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
