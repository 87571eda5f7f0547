"""Score a BOP results CSV against a split's ground truth and print the model's metrics table.

Usage:
    python -m dclpose.clients.evaluate --dataset data/demo --split test --results out/results.csv \\
        [--model-dir artifacts/demo] [--targets-file data/demo/test_targets_bop19.json] [--min-visib-fract 0.1]

The table is ``dclpose.core.metrics.format_markdown(summarize(records))`` with records from
``dclpose.core.evaluation.pose_error_record`` on ``dclpose.core.objects.load_object_models`` — the code
``dclpose.model.evaluate`` uses, so a service run and a checkpoint evaluation on the same split print
comparable tables. The scores equal bop_toolkit's: ADD, ADD-S, MSSD and MSPD over the model
file's vertices (``models_eval/`` where the dataset has it, else ``models/``), MSSD / MSPD over
bop_toolkit's symmetry set; "ADD(-S) < 0.1 d" uses ADD-S for any object with a declared symmetry
(discrete or continuous) and 0.1 x the models_info diameter; RE is symmetry-aware (the raw
geodesic angle is ``re_raw_deg`` in the records). The ADD-S AUC is YCB-Video's as DenseFusion
reports it: accuracy over thresholds 0 .. 0.1 m, integrated exactly over the sorted distances.
``--model-dir`` / ``--n-points`` only set the N_Y points the network's view is sampled with (no
score depends on them).

Scored instances: those that count under ``dclpose.core.bop.scene.TargetFilter`` (visib_fract >= 0.1
and >= 100 visible pixels by default: the instances model.evaluate scores and clients.batch
sends). Matching (as BOP's 2019 protocol): per (scene, image, object), the estimates with the
highest scores, as many as there are ground-truth instances, are paired greedily by lowest
ADD(-S). Reported outside the table, by reason: the instances not scored (the filter), the scored
ones without an estimate (refused by the service, with its error code, or not sent, when the
batch journal results.jsonl next to the CSV, or --journal, says so; else "no estimate"), and the
estimates not matched to a scored instance.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

from dclpose.clients.sources import add_visibility_options
from dclpose.core.bop.results import PoseResult, read_results_csv
from dclpose.core.bop.scene import MIN_PX_VISIB, MIN_VISIB_FRACT, BopSplit, GtPose, Target, TargetFilter
from dclpose.core.evaluation import add_or_adds_eval_m, pose_error_record
from dclpose.core.metrics import PoseErrorRecord, format_markdown, summarize
from dclpose.core.objects import ObjectModel, load_object_models

DEFAULT_N_POINTS = 1024  # DCLConfig.n_model
NO_ESTIMATE = "no estimate"
NOT_SENT = "not sent (no such target in the batch journal)"


def _counts(c) -> dict:
    return dict(sorted(Counter(c).items(), key=lambda kv: (-kv[1], kv[0])))


@dataclass
class Evaluation:
    """The records of matched estimates and the coverage counts.

    ``n_gt``: scored ground-truth instances; ``skipped_by_reason``: instances not scored, by
    reason (the visibility filter); ``missed_by_reason``: scored instances without a matched
    estimate, by reason (refused by the service, with its code; not sent; no estimate);
    ``extra_by_reason``: estimates not matched to a scored instance, by reason.
    """

    records: list[PoseErrorRecord]
    n_gt: int = 0
    n_missed: int = 0
    n_extra_estimates: int = 0
    missed_by_obj: dict = field(default_factory=dict)
    skipped_by_reason: dict = field(default_factory=dict)
    missed_by_reason: dict = field(default_factory=dict)
    extra_by_reason: dict = field(default_factory=dict)

    def coverage_text(self) -> str:
        matched = self.n_gt - self.n_missed
        pct = 100.0 * matched / self.n_gt if self.n_gt else 0.0
        lines = [
            f"{matched} of {self.n_gt} ground-truth targets have an estimate ({pct:.1f} %); "
            f"{self.n_missed} missed, {self.n_extra_estimates} estimates unmatched"
        ]
        for title, counts in (
            ("not scored", self.skipped_by_reason),
            ("missed", self.missed_by_reason),
            ("estimates unmatched", self.extra_by_reason),
        ):
            if counts:
                lines.append(f"- {title}: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
        return "\n".join(lines)

    def counts_json(self) -> dict:
        return {
            "n_gt": self.n_gt,
            "n_missed": self.n_missed,
            "n_extra_estimates": self.n_extra_estimates,
            "missed_by_obj": self.missed_by_obj,
            "skipped_by_reason": self.skipped_by_reason,
            "missed_by_reason": self.missed_by_reason,
            "extra_by_reason": self.extra_by_reason,
        }


def _image_width(split: BopSplit, scene_id: int, im_id: int, cache: dict) -> float:
    """The width (px) of one image, from its own file's header (MSPD thresholds scale with it).

    Read per image, not from the dataset's camera.json: a split may mix resolutions (BOP allows
    per-image cameras; the generator's test_cam has 640 x 480 and 1280 x 720 frames). Pillow reads
    only the header, so this costs no decode; cached per image.
    """
    key = (scene_id, im_id)
    if key not in cache:
        from PIL import Image

        with Image.open(split.scene(scene_id).rgb_path(im_id)) as im:
            cache[key] = float(im.size[0])
    return cache[key]


def target_filter(
    min_visib_fract: float | None = MIN_VISIB_FRACT, min_px_visib: int | None = MIN_PX_VISIB
) -> TargetFilter:
    """The shared definition of the instances that count (``dclpose.core.bop.scene.TargetFilter``)."""
    return TargetFilter(min_visib_fract, min_px_visib)


def scored_targets(
    bop: BopSplit, targets_file=None, flt: TargetFilter = TargetFilter(), obj_ids=None
) -> tuple[list[Target], Counter]:
    """Returns (the ground-truth instances scored, Counter of reason -> instances not scored)."""
    counted, skipped = bop.counted_targets(flt, obj_ids=obj_ids, targets_file=targets_file)
    return [t for t in counted if t.pose is not None], skipped


def ground_truth_targets(
    bop: BopSplit,
    targets_file=None,
    min_visib_fract: float | None = MIN_VISIB_FRACT,
    obj_ids=None,
    min_px_visib: int | None = MIN_PX_VISIB,
) -> list[Target]:
    """Returns the split's ground-truth instances that are scored (``TargetFilter``: the instances
    model.crops.extract_crops selects and clients.batch sends)."""
    return scored_targets(bop, targets_file, target_filter(min_visib_fract, min_px_visib), obj_ids)[0]


def journal_outcomes(jsonl: Path | None) -> dict | None:
    """(scene_id, im_id, obj_id) -> (targets sent, Counter of refusal code) from a batch journal
    (``dclpose.clients.batch``'s results.jsonl); None without a journal."""
    if jsonl is None or not Path(jsonl).is_file():
        return None
    from dclpose.clients.journal import JournalError, read_journal

    try:
        records = read_journal(Path(jsonl))
    except JournalError as err:
        raise ValueError(str(err)) from None
    out: dict = {}
    for rec in records:
        sent = [int(t["obj_id"]) for t in rec.get("targets", [])]
        results = (rec.get("response") or {}).get("results") or []
        for k, obj in enumerate(sent):
            key = (int(rec["scene_id"]), int(rec["im_id"]), obj)
            n, refused = out.setdefault(key, (0, Counter()))
            if rec.get("status") != "ok":
                refused[f"refused: {(rec.get('error') or {}).get('code', 'error')} (whole image)"] += 1
            elif k < len(results) and results[k].get("R") is None:
                refused[f"refused: {(results[k].get('error') or {}).get('code', 'no_pose')}"] += 1
            out[key] = (n + 1, refused)
    return out


def _missed_reasons(key: tuple, n_gt: int, n_missed: int, journal: dict | None) -> list[str]:
    """Why ``n_missed`` of the ``n_gt`` scored instances of (scene, image, object) have no estimate:
    not sent (the journal has fewer targets of the object in that image), refused by the service
    (with its error code), else no estimate (no journal, or the CSV lacks the answered pose)."""
    if journal is None:
        return [NO_ESTIMATE] * n_missed
    n_sent, refused = journal.get(key, (0, Counter()))
    reasons = [NOT_SENT] * min(n_missed, max(0, n_gt - n_sent))
    for why, count in refused.items():
        reasons += [why] * count
    return (reasons + [NO_ESTIMATE] * n_missed)[:n_missed]


def _gt_pose(t: Target) -> GtPose:
    """The ground-truth pose of an instance to score (a target read without ground truth has none)."""
    if t.pose is None:
        raise ValueError(f"target {t.scene_id}/{t.im_id}/obj {t.obj_id} has no ground-truth pose to score against")
    return t.pose


def evaluate_results(
    bop: BopSplit,
    targets: list[Target],
    results: list[PoseResult],
    objects: dict[int, ObjectModel],
    journal: dict | None = None,
    not_scored: list[Target] | None = None,
) -> Evaluation:
    """Returns the metric records of ``results`` matched to the ground-truth instances ``targets``.

    ``journal`` (:func:`journal_outcomes`) explains the misses; ``not_scored`` (ground-truth
    instances left out by the filter) explains unmatched estimates of those instances.
    """
    gts: dict[tuple, list] = defaultdict(list)
    for t in targets:
        gts[(t.scene_id, t.im_id, t.obj_id)].append(t)
    ests: dict[tuple, list[PoseResult]] = defaultdict(list)
    for r in results:
        ests[(r.scene_id, r.im_id, r.obj_id)].append(r)
    unscored = Counter((t.scene_id, t.im_id, t.obj_id) for t in not_scored or [])
    out = Evaluation(records=[])
    missed_reasons: Counter = Counter()
    width_cache: dict = {}
    for key in sorted(gts):
        targets = gts[key]
        out.n_gt += len(targets)
        obj = objects.get(key[2])
        if obj is None:
            raise ValueError(f"object {key[2]} has no model; pass the models folder that has it")
        cands = sorted(ests.get(key, []), key=lambda r: -r.score)[: len(targets)]
        pairs = sorted(
            (
                (add_or_adds_eval_m(e.R, e.t_m, _gt_pose(t).R, _gt_pose(t).t_m, obj), i, j)
                for i, e in enumerate(cands)
                for j, t in enumerate(targets)
            ),
            key=lambda p: p[0],
        )
        used_e, used_t = set(), set()
        cam = bop.scene(key[0]).camera(key[1])
        for _, i, j in pairs:
            if i in used_e or j in used_t:
                continue
            used_e.add(i)
            used_t.add(j)
            e, t = cands[i], targets[j]
            gt = _gt_pose(t)
            out.records.append(
                pose_error_record(
                    e.R,
                    e.t_m,
                    gt.R,
                    gt.t_m,
                    obj,
                    None if t.info is None else t.info.visib_fract,
                    cam.K,
                    _image_width(bop, key[0], key[1], width_cache),
                )
            )
        missed = len(targets) - len(used_t)
        out.n_missed += missed
        if missed:
            out.missed_by_obj[key[2]] = out.missed_by_obj.get(key[2], 0) + missed
            missed_reasons.update(_missed_reasons(key, len(targets), missed, journal))
    out.n_extra_estimates = len(results) - len(out.records)
    out.missed_by_reason = _counts(missed_reasons)
    extra: Counter = Counter()
    for key, es in ests.items():
        n_extra = len(es) - min(len(es), len(gts.get(key, [])))
        if n_extra:
            on_unscored = min(n_extra, unscored.get(key, 0))
            extra["of a ground-truth instance not scored"] += on_unscored
            rest = n_extra - on_unscored
            extra["more estimates than scored instances" if key in gts else "no such ground-truth instance"] += rest
    out.extra_by_reason = _counts({k: v for k, v in extra.items() if v})
    return out


def model_points_n(model_dir: Path | None, n_points: int | None) -> int:
    """Returns N_Y: --n-points, else the manifest's n_model, else DEFAULT_N_POINTS."""
    if n_points is not None:
        return n_points
    if model_dir is not None:
        return int(json.loads((Path(model_dir) / "manifest.json").read_text())["n_model"])
    return DEFAULT_N_POINTS


def report(ev: Evaluation, title: str) -> str:
    """Returns the markdown report: a title line, the coverage line and the metrics table."""
    lines = [f"# {title}", "", ev.coverage_text(), ""]
    lines.append(format_markdown(summarize(ev.records)) if ev.records else "(no estimate matched a target)")
    return "\n".join(lines) + "\n"


def run_evaluation(
    root,
    split: str,
    results_csv,
    models_dir=None,
    n_points: int = DEFAULT_N_POINTS,
    targets_file=None,
    min_visib_fract: float | None = MIN_VISIB_FRACT,
    obj_ids=None,
    min_px_visib: int | None = MIN_PX_VISIB,
    journal="auto",
) -> tuple[Evaluation, str]:
    """Returns (evaluation, markdown report) of a results CSV.

    ``journal``: the batch journal that explains misses ("auto": results.jsonl next to the CSV
    if there is one; None: none).
    """
    results = read_results_csv(results_csv)
    bop = BopSplit(root, split)
    flt = target_filter(min_visib_fract, min_px_visib)
    targets, skipped = scored_targets(bop, targets_file, flt, obj_ids)
    every = [t for t in bop.targets(obj_ids=obj_ids, targets_file=targets_file) if t.pose is not None]
    kept = {(t.scene_id, t.im_id, t.gt_idx) for t in targets}
    not_scored = [t for t in every if (t.scene_id, t.im_id, t.gt_idx) not in kept]
    models_dir = Path(models_dir) if models_dir is not None else Path(root) / "models"
    objects = load_object_models(models_dir, n_points, seed=0, obj_ids=sorted({t.obj_id for t in targets}))
    if journal == "auto":
        journal = Path(results_csv).with_name("results.jsonl")
    ev = evaluate_results(bop, targets, results, objects, journal_outcomes(journal), not_scored)
    ev.skipped_by_reason = _counts(skipped)
    title = f"{results_csv} on `{split}` ({len(ev.records)} targets, scored over the models' vertices)"
    return ev, report(ev, title)


def build_parser() -> argparse.ArgumentParser:
    from dclpose.clients.batch import _Help

    ap = argparse.ArgumentParser(prog="python -m dclpose.clients.evaluate", description=__doc__, formatter_class=_Help)
    ap.add_argument("--dataset", type=Path, required=True, help="BOP dataset root")
    ap.add_argument("--split", default="test", help="split folder with scene_gt.json")
    ap.add_argument("--results", type=Path, required=True, help="BOP results CSV")
    ap.add_argument("--models-dir", type=Path, default=None, help="BOP models folder (default DATASET/models)")
    ap.add_argument(
        "--model-dir", type=Path, default=None, help="the service's artefact folder: N_Y model points from its manifest"
    )
    ap.add_argument(
        "--n-points",
        type=int,
        default=None,
        help=f"model points per object (default: the manifest's n_model, else {DEFAULT_N_POINTS})",
    )
    ap.add_argument("--targets-file", type=Path, default=None, help="e.g. test_targets_bop19.json")
    add_visibility_options(
        ap,
        MIN_VISIB_FRACT,
        MIN_PX_VISIB,
        "ground-truth instances less visible than this are not scored (as model.evaluate and clients.batch)",
        "nor those with fewer visible pixels (as model.evaluate and clients.batch)",
    )
    ap.add_argument("--all-targets", action="store_true", help="score every ground-truth instance (no filter)")
    ap.add_argument(
        "--journal",
        type=Path,
        default=None,
        help="the batch journal that says why targets were missed (default: results.jsonl next to "
        "--results, if there is one)",
    )
    ap.add_argument(
        "--obj-ids",
        type=lambda s: [int(x) for x in s.split(",") if x],
        default=None,
        help="comma-separated object ids to score",
    )
    ap.add_argument("--out-json", type=Path, default=None, help="also write the table and counts as JSON")
    return ap


def main(argv: list[str] | None = None) -> int:
    from dclpose.clients.batch import error_text

    args = build_parser().parse_args(argv)
    flt = (None, None) if args.all_targets else (args.min_visib_fract, args.min_px_visib)
    try:
        n = model_points_n(args.model_dir, args.n_points)
        ev, text = run_evaluation(
            args.dataset,
            args.split,
            args.results,
            args.models_dir,
            n,
            args.targets_file,
            flt[0],
            args.obj_ids,
            flt[1],
            args.journal or "auto",
        )
    except (ValueError, FileNotFoundError, KeyError) as err:  # bad inputs: one line, no traceback
        print(f"error: {error_text(err)}", file=sys.stderr)
        return 2
    print(text, end="")
    if args.out_json is not None:
        table = summarize(ev.records) if ev.records else None
        args.out_json.write_text(
            json.dumps(
                {
                    **ev.counts_json(),
                    "n_model_points": n,
                    "mean": None if table is None else table.mean,
                    "per_object": None if table is None else table.rows,
                },
                indent=2,
                default=float,
            )
        )
    return 0 if ev.records else 1


if __name__ == "__main__":
    sys.exit(main())
