"""How far can a served pose's ``fit_score`` be trusted as a sign that the pose is right?

Sends every scored target of BOP splits through the pose service (the batch client, as a user
would run it: ``dclpose.clients.batch``, one journal per split), then joins each answer with the
split's ground truth: a target is *correct* when its ADD(-S) is below 0.1 x the object's diameter
(the same score as ``dclpose.clients.evaluate``). Per group of objects it prints, for thresholds of
``fit_score`` (the fraction of observed points within 0.05 d of the posed model, docs/API.md):

- kept: the share of targets answered with ``fit_score >= threshold``;
- precision: the share of the kept ones that are correct (how far "fit >= threshold" can be trusted);
- recall: the share of the correct answers that are kept;
- correct below: the share of the rejected ones that were right after all;

and, for comparison, the precision of the network's ``confidence`` when it keeps the same share of
targets (its scale is its own), the area under each signal's ROC curve (the chance a correct answer
scores above a wrong one), and per object the accuracy and the median scores of right and wrong answers. Targets
the service refused count as wrong and unkept. Every target is written to ``targets.csv``.

Usage (a service on the artefact folder is started on 127.0.0.1 for the run, or ``--url``):
    python bench/fit_calibration.py --serve runs/own4/artifacts_init --dataset runs/own4/data \\
        --splits test test_noisy test_masks test_cam --group new=9-12 --group demo=1-8 --out runs/fitcal_init

``--onboard 9-12`` first onboards those objects' meshes of the dataset (``models/obj_*.ply``, mm, with
their declared symmetries) through ``POST /v1/objects``, as a user onboards a new object: serve the
demo artefacts (which do not have them) and the service answers them as onboarded objects.
``--env POSE_X=v`` sets the started service's settings (e.g. ``POSE_HYPOTHESES=off``).

Resumable: a rerun skips the images already in each split's journal (``OUT/<split>/results.jsonl``).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dclpose.core.bop.scene import BopSplit  # noqa: E402
from dclpose.core.evaluation import add_or_adds_eval_m  # noqa: E402
from dclpose.core.objects import load_object_models  # noqa: E402
from dclpose.core.units import MM_PER_M  # noqa: E402

THRESHOLDS = (0.3, 0.5, 0.6, 0.7, 0.8, 0.9)
CORRECT_FRACTION_OF_D = 0.1


def parse_ids(text: str) -> list[int]:
    """'9-12' or '1,3,5' or '1-3,7' -> ids."""
    out: list[int] = []
    for part in text.split(","):
        if "-" in part:
            lo, hi = (int(x) for x in part.split("-", 1))
            out += list(range(lo, hi + 1))
        elif part:
            out.append(int(part))
    return out


def parse_group(text: str) -> tuple[str, list[int]]:
    name, sep, ids = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"--group wants NAME=IDS (e.g. new=9-12), got {text!r}")
    try:
        return name, parse_ids(ids)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--group {text!r}: ids like 9-12 or 1,3,5") from None


def run_split(url: str, dataset: Path, split: str, out: Path, concurrency: int) -> None:
    """One batch run of the split (resumes its journal); the CSV score is the fit score."""
    from dclpose.clients.batch import main as batch_main

    argv = ["--dataset", str(dataset), "--split", split, "--url", url, "--out", str(out)]
    argv += ["--score", "fit", "--concurrency", str(concurrency)]
    rc = batch_main(argv)
    if rc not in (0, 1):
        raise SystemExit(f"the batch client exited with {rc} on {split}")


def target_rows(dataset: Path, split: str, journal: Path, objects: dict) -> list[dict]:
    """One row per journaled target: its fit score, confidence, ADD(-S) error (mm) and correctness."""
    bop = BopSplit(dataset, split)
    gts = {(t.scene_id, t.im_id, t.gt_idx): t for t in bop.targets() if t.pose is not None}
    rows = []
    for line in journal.read_text().splitlines():
        rec = json.loads(line)
        answers = {}
        if rec.get("status") == "ok" and rec.get("response"):
            answers = {r["mask"]: r for r in rec["response"]["results"]}
        for i, tgt in enumerate(rec["targets"]):
            gt = gts[(rec["scene_id"], rec["im_id"], tgt["gt_idx"])]
            obj = objects[gt.obj_id]
            r = answers.get(f"mask_{i}")
            row = {"split": split, "scene_id": rec["scene_id"], "im_id": rec["im_id"], "gt_idx": tgt["gt_idx"]}
            row["obj_id"] = gt.obj_id
            if r is None or r.get("error") or r.get("R") is None:
                code = (r or {}).get("error") or rec.get("error") or {}
                row.update(fit=None, confidence=None, err_mm=None, correct=False, refused=str(code.get("code", "?")))
            else:
                if r.get("t_unit", "mm") != "mm":
                    raise SystemExit(f"{journal}: answers in {r['t_unit']!r}; ask for mm")
                R = np.asarray(r["R"], np.float64)
                t_m = np.asarray(r["t"], np.float64) / MM_PER_M
                err_m = add_or_adds_eval_m(R, t_m, gt.pose.R, gt.pose.t_m, obj)
                row.update(
                    fit=float(r["fit_score"]),
                    confidence=float(r["confidence"]),
                    err_mm=err_m * MM_PER_M,
                    correct=bool(err_m < CORRECT_FRACTION_OF_D * obj.diameter_m),
                    refused="",
                )
            rows.append(row)
    return rows


def auroc(score: np.ndarray, positive: np.ndarray) -> float:
    """P(score of a positive > score of a negative), ties half (Mann-Whitney); nan with one class."""
    pos, neg = score[positive], score[~positive]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    both = np.concatenate([pos, neg])
    order = both.argsort(kind="mergesort")
    ranks = np.empty(len(both), np.float64)
    sorted_scores = both[order]
    # average ranks over ties
    _, first, counts = np.unique(sorted_scores, return_index=True, return_counts=True)
    avg = first + (counts - 1) / 2.0
    ranks[order] = np.repeat(avg, counts)
    return float((ranks[: len(pos)].sum() - len(pos) * (len(pos) - 1) / 2.0) / (len(pos) * len(neg)))


def kept_table(rows: list[dict], thresholds) -> list[str]:
    """Per fit threshold: the fit's kept share, precision, recall and correct-below; then the
    confidence's precision when it keeps the same share of targets (its own scale differs)."""
    n = len(rows)
    fit = np.array([-1.0 if r["fit"] is None else r["fit"] for r in rows], np.float64)
    conf = np.array([-1.0 if r["confidence"] is None else r["confidence"] for r in rows], np.float64)
    correct = np.array([r["correct"] for r in rows], bool)
    pct = lambda a, b: 100.0 * a / b if b else float("nan")  # noqa: E731
    lines = [
        "| fit_score >= | kept (%) | precision (%) | recall (%) | correct below (%) "
        "| confidence, same share kept: precision (%) |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for tau in thresholds:
        kept = fit >= tau
        k = int(kept.sum())
        top = np.argsort(-conf, kind="stable")[:k]  # the k most confident answers
        lines.append(
            f"| {tau:.2f} | {pct(k, n):.1f} | {pct(correct[kept].sum(), k):.1f} | "
            f"{pct(correct[kept].sum(), correct.sum()):.1f} | {pct(correct[~kept].sum(), n - k):.1f} | "
            f"{pct(correct[top].sum(), k):.1f} |"
        )
    return lines


def object_table(rows: list[dict]) -> list[str]:
    lines = [
        "| obj | targets | ADD(-S) < 0.1 d (%) | median fit_score, correct | median fit_score, wrong "
        "| median confidence, correct | median confidence, wrong |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    med = lambda a: f"{np.median(a):.3f}" if len(a) else "-"  # noqa: E731
    for oid in sorted({r["obj_id"] for r in rows}):
        sel = [r for r in rows if r["obj_id"] == oid and r["fit"] is not None]
        ok = [r for r in sel if r["correct"]]
        bad = [r for r in sel if not r["correct"]]
        n = sum(1 for r in rows if r["obj_id"] == oid)
        lines.append(
            f"| {oid} | {n} | {100.0 * len(ok) / n:.1f} | {med([r['fit'] for r in ok])} | "
            f"{med([r['fit'] for r in bad])} | {med([r['confidence'] for r in ok])} | "
            f"{med([r['confidence'] for r in bad])} |"
        )
    return lines


def report(rows: list[dict], groups: list[tuple[str, list[int]]], thresholds) -> str:
    out = []
    for name, ids in groups:
        sel = [r for r in rows if r["obj_id"] in ids]
        if not sel:
            out += [f"## {name} (objects {ids}): no targets", ""]
            continue
        correct = np.array([r["correct"] for r in sel], bool)
        answered = sum(r["fit"] is not None for r in sel)
        fit = np.array([-1.0 if r["fit"] is None else r["fit"] for r in sel])
        conf = np.array([-1.0 if r["confidence"] is None else r["confidence"] for r in sel])
        out += [
            f"## {name} (objects {', '.join(map(str, ids))}): {len(sel)} targets, {answered} answered, "
            f"ADD(-S) < 0.1 d {100.0 * correct.mean():.1f} %",
            "",
            f"AUROC (a correct answer scores above a wrong one): fit_score {auroc(fit, correct):.3f}, "
            f"confidence {auroc(conf, correct):.3f}",
            "",
            *kept_table(sel, thresholds),
            "",
            *object_table(sel),
            "",
        ]
    return "\n".join(out)


def onboard(url: str, models_dir: Path, ids: list[int]) -> None:
    """POSTs each object's BOP mesh (mm) with its declared symmetries, as a user onboards one."""
    from dclpose.clients.client import PoseClient

    info = json.loads((models_dir / "models_info.json").read_text())
    with PoseClient(url) as client:
        have = {o.object_id: o.source for o in client.objects()}
        for oid in ids:
            if have.get(oid) == "onboarded":  # a resumed run: kept in the onboarding folder
                print(f"object {oid} is onboarded already", flush=True)
                continue
            e = info[str(oid)]
            sym = {k: e[k] for k in ("symmetries_discrete", "symmetries_continuous") if e.get(k)} or None
            o = client.onboard(models_dir / f"obj_{oid:06d}.ply", "mm", object_id=oid, symmetries=sym)
            print(f"onboarded object {o.object_id} ({o.source}; warnings: {[w.code for w in o.warnings]})", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", type=Path, required=True, help="BOP root with models/ and the splits")
    ap.add_argument("--splits", nargs="+", default=["test"])
    ap.add_argument("--serve", type=Path, help="start a service on this artefact folder (127.0.0.1) for the run")
    ap.add_argument("--url", help="a running service instead of --serve")
    ap.add_argument("--threads", type=int, default=2, help="--serve: the service's threads")
    ap.add_argument("--concurrency", type=int, default=2, help="requests in flight")
    ap.add_argument("--group", type=parse_group, action="append", default=None, help="NAME=IDS, e.g. new=9-12")
    ap.add_argument("--thresholds", type=float, nargs="+", default=list(THRESHOLDS))
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--onboard", type=parse_ids, default=[], help="onboard these ids' meshes first, e.g. 9-12")
    ap.add_argument("--env", action="append", default=[], help="--serve: POSE_X=value for the service")
    args = ap.parse_args(argv)
    if (args.serve is None) == (args.url is None):
        ap.error("give one of --serve ARTIFACTS and --url URL")
    args.out.mkdir(parents=True, exist_ok=True)

    def run_all(url: str) -> None:
        if args.onboard:
            onboard(url, args.dataset / "models", args.onboard)
        for split in args.splits:
            print(f"== {split}", flush=True)
            run_split(url, args.dataset, split, args.out / split, args.concurrency)

    if args.serve is not None:
        from dclpose.clients.demo import running_service

        env = dict(e.split("=", 1) for e in args.env)
        if args.onboard:  # never into the artefact folder (its default onboarded/ would outlive the run)
            env.setdefault("POSE_ONBOARD_DIR", str((args.out / "onboarded").resolve()))
        with running_service(args.serve, args.threads, env=env, log=args.out / "service.log") as url:
            run_all(url)
    else:
        run_all(args.url)
    objects = load_object_models(args.dataset / "models", 1024, seed=0)
    rows = []
    for split in args.splits:
        rows += target_rows(args.dataset, split, args.out / split / "results.jsonl", objects)
    with open(args.out / "targets.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    groups = args.group or [("all", sorted({r["obj_id"] for r in rows}))]
    source = args.serve or args.url
    title = f"# fit_score as a correctness signal: {source} on {args.dataset} ({', '.join(args.splits)})"
    text = title + "\n\n" + report(rows, groups, args.thresholds)
    (args.out / "calibration.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
