"""The paper's ablations at equal, short training budgets: FDA none / P2P / C2C / both, with and
without confidence, direct regression vs least squares, refinement 0 / 1 / 2.

Usage:
    python bench/ablations.py --data data/demo --out runs/ablation --steps 800 --table docs/ablations.md

Every variant trains from scratch with the same preset, seed, batch, step count and schedule
(``python -m dclpose.model.train ... --max-steps STEPS``, no validation, the last checkpoint is used), then
is evaluated on the same test split with ``python -m dclpose.model.evaluate``. The least-squares row and the
refinement rows reuse the "both" network: its FDA correspondences and confidences solved by
weighted Kabsch (``--pose-head lsq``), and its refiner run for fewer iterations
(``--refine-iters``), so they differ from the default in the pose solver alone.

Resumable: a variant whose run folder holds a finished ``last.pt`` is not retrained, and an
evaluation whose ``metrics.json`` exists is not redone. Prints one markdown table (mean over
objects) and writes it to ``--table``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import time
from datetime import date
from pathlib import Path

# (name, config overrides, extra training arguments): trained from scratch
TRAINED = [
    ("both", [], []),
    ("none", ["fda=none"], []),
    ("p2p", ["fda=p2p"], []),
    ("c2c", ["fda=c2c"], []),
    ("both_noconf", ["use_confidence=false"], []),
    ("both_seed1", [], ["--seed", "1"]),  # the default again with another seed: the seed-to-seed spread
]
# (row label, trained variant, extra evaluate arguments)
ROWS = [
    ("FDA none", "none", []),
    ("FDA P2P only", "p2p", []),
    ("FDA C2C only", "c2c", []),
    ("FDA both (default)", "both", []),
    ("both, no confidence (plain mean pooling)", "both_noconf", []),
    ("both, least squares (weighted Kabsch) instead of direct", "both", ["--pose-head", "lsq"]),
    ("both, refinement 0 iterations", "both", ["--refine-iters", "0"]),
    ("both, refinement 1 iteration", "both", ["--refine-iters", "1"]),
    ("FDA both, training seed 1 (the spread between seeds)", "both_seed1", []),
]


def run(cmd: list[str]) -> None:
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def finished(run_dir: Path, steps: int) -> bool:
    last = run_dir / "last.pt"
    if not last.exists():
        return False
    import torch

    return int(torch.load(last, map_location="cpu", weights_only=False)["schedule"]["step"]) >= steps


def eval_dir(run_dir: Path, extra: list[str]) -> Path:
    return run_dir / ("eval_" + ("_".join(a.strip("-").replace("-", "") for a in extra) or "default"))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    ap.add_argument("--data", type=Path, required=True, help="BOP dataset root with train and test splits")
    ap.add_argument("--out", type=Path, required=True, help="folder for one run folder per variant")
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--steps", type=int, default=800, help="training steps per variant (equal for all)")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--split", default="test", help="evaluation split")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: all usable CPUs)")
    ap.add_argument("--only", nargs="*", default=None, help="train/evaluate only these variants")
    ap.add_argument("--table", type=Path, default=None, help="also write the markdown table here")
    args = ap.parse_args(argv)
    from dclpose.model.evaluate import checkpoint_command
    from dclpose.model.train import fixed_budget_command

    threads = ["--threads", str(args.threads)] if args.threads else []

    wall = {}
    for name, overrides, extra_train in TRAINED:
        if args.only and name not in args.only:
            continue
        run_dir = args.out / name
        if not finished(run_dir, args.steps):
            t0 = time.perf_counter()
            sets = ["--set", *overrides] if overrides else []
            options = ["--preset", args.preset, "--seed", str(args.seed), *threads, *sets, *extra_train]
            run(fixed_budget_command(args.data, run_dir, args.steps, args.batch_size, *options))
            wall[name] = time.perf_counter() - t0
        for _label, variant, extra in ROWS:
            if variant != name:
                continue
            ev = eval_dir(run_dir, extra)
            if not (ev / "metrics.json").exists():
                run(checkpoint_command(run_dir / "last.pt", args.data, args.split, ev, *threads, *extra))

    lines = [
        f"Ablations, {args.preset} preset, {args.steps} steps x batch {args.batch_size} "
        f"({args.steps * args.batch_size} samples) each from scratch, seed {args.seed}, bf16; "
        f"`{args.split}` split; mean over objects. {date.today()}, {platform.node()} "
        f"({len(os.sched_getaffinity(0))} CPUs).",
        "",
        "| variant | targets | ADD-S AUC (%) | ADD-S < 2 cm (%) | ADD(-S) < 0.1 d (%) | RE median (deg) "
        "| TE mean (mm) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for label, variant, extra in ROWS:
        path = eval_dir(args.out / variant, extra) / "metrics.json"
        if not path.exists():
            lines.append(f"| {label} | not run | | | | | |")
            continue
        s = json.loads(path.read_text())
        m = s["mean"]
        lines.append(
            f"| {label} | {s['n_targets']} | {m['adds_auc']:.2f} | {m['adds_lt_2cm']:.2f} | "
            f"{m['add_s_lt_0_1d']:.2f} | {m['re_median_deg']:.1f} | {m['te_mean_mm']:.2f} |"
        )
    table = "\n".join(lines) + "\n"
    print(table)
    if args.table:
        args.table.write_text(table)


if __name__ == "__main__":
    main()
