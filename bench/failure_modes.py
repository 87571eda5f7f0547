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
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

CLASSES = ("rotation >= 30 deg", "rotation 5-30 deg", "near miss")


def classify(re_deg: float) -> str:
    if re_deg >= 30.0:
        return CLASSES[0]
    if re_deg >= 5.0:
        return CLASSES[1]
    return CLASSES[2]


def failure_table(records) -> list[dict]:
    """Returns one row per object of the records (PoseErrorRecord): misses by class."""
    rows = []
    for obj in sorted({r.obj_id for r in records}):
        rs = [r for r in records if r.obj_id == obj]
        err = np.array([(r.adds_m if r.symmetric else r.add_m) / (0.1 * r.diameter_m) for r in rs])
        miss = [r for r, e in zip(rs, err) if e >= 1.0]
        counts = {c: 0 for c in CLASSES}
        for r in miss:
            counts[classify(r.re_deg)] += 1
        rows.append(
            {
                "obj_id": obj,
                "n": len(rs),
                "misses": len(miss),
                **{c: counts[c] for c in CLASSES},
                "miss_re_median_deg": float(np.median([r.re_deg for r in miss])) if miss else None,
                "miss_err_median_x01d": float(np.median(err[err >= 1.0])) if miss else None,
            }
        )
    return rows


def markdown(split: str, rows: list[dict]) -> str:
    head = (
        "| split | obj | targets | misses | "
        + " | ".join(CLASSES)
        + " | misses' median RE (deg) | misses' median ADD(-S) / 0.1 d |"
    )
    lines = [head, "|" + "---|" * 4 + "---:|" * (len(CLASSES) + 2)]
    for r in rows:
        share = [f"{r[c]} ({100 * r[c] / r['misses']:.0f} %)" if r["misses"] else "0" for c in CLASSES]
        re_med = "-" if r["miss_re_median_deg"] is None else f"{r['miss_re_median_deg']:.1f}"
        err_med = "-" if r["miss_err_median_x01d"] is None else f"{r['miss_err_median_x01d']:.2f}"
        lines.append(
            f"| {split} | {r['obj_id']} | {r['n']} | {r['misses']} | "
            + " | ".join(share)
            + f" | {re_med} | {err_med} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", type=Path, required=True, help="BOP dataset root (models/, the splits)")
    ap.add_argument("--results", type=Path, required=True, help="folder of SPLIT/results.csv")
    ap.add_argument("--splits", nargs="+", default=["test"])
    ap.add_argument("--obj-ids", type=int, nargs="+", help="only these objects")
    ap.add_argument("--json", type=Path, help="also write the rows as JSON")
    args = ap.parse_args(argv)
    from dclpose.clients.evaluate import run_evaluation

    out = {}
    for split in args.splits:
        csv = args.results / split / "results.csv"
        if not csv.is_file():
            ap.error(f"no {csv}")
        ev, _ = run_evaluation(args.dataset, split, csv, obj_ids=args.obj_ids, journal=None)
        out[split] = failure_table(ev.records)
    for i, (split, rows) in enumerate(out.items()):
        table = markdown(split, rows)
        print(table if i == 0 else "\n".join(table.splitlines()[2:]))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
