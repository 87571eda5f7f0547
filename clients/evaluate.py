"""Score a BOP results CSV against a split's ground truth and print the model's metrics table.

Usage:
    python -m clients.evaluate --dataset data/demo --split test --results out/results.csv \\
        [--model-dir artifacts/demo] [--targets-file data/demo/test_targets_bop19.json] [--min-visib-fract 0.1]

The table is ``posecore.metrics.format_markdown(summarize(records))`` with records from
``posecore.evaluation.pose_error_record`` on ``posecore.objects.load_object_models`` points —
the code ``model.evaluate`` uses, so a service run and a checkpoint evaluation on the same split
print comparable tables. Use the model's N_Y points (``--model-dir`` reads ``n_model`` from its
manifest; else ``--n-points``, default 1024) for identical numbers.

Scored instances: those model.evaluate scores (visib_fract >= 0.1 and >= 100 visible pixels,
by default). Matching (as BOP's 2019 protocol): per (scene, image, object), the estimates with the highest
scores, as many as there are ground-truth instances, are paired greedily by lowest ADD(-S).
Ground-truth instances without an estimate are reported as missed, outside the table.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

from posecore.bop.results import PoseResult, read_results_csv
from posecore.bop.scene import BopSplit, Target
from posecore.evaluation import pose_error_record
from posecore.imageio import read_rgb
from posecore.metrics import PoseErrorRecord, add_or_adds_m, format_markdown, summarize
from posecore.objects import ObjectModel, load_object_models

DEFAULT_N_POINTS = 1024  # DCLConfig.n_model
MIN_VISIB_FRACT = 0.1  # model.crops.extract_crops' defaults: the instances model.evaluate scores
MIN_PX_VISIB = 100


@dataclass
class Evaluation:
    """The records of matched estimates and the coverage counts."""

    records: list[PoseErrorRecord]
    n_gt: int = 0
    n_missed: int = 0
    n_extra_estimates: int = 0
    missed_by_obj: dict = field(default_factory=dict)

    def coverage_text(self) -> str:
        matched = self.n_gt - self.n_missed
        pct = 100.0 * matched / self.n_gt if self.n_gt else 0.0
        return (f"{matched} of {self.n_gt} ground-truth targets have an estimate ({pct:.1f} %); "
                f"{self.n_missed} missed, {self.n_extra_estimates} estimates unmatched")


def _image_width(split: BopSplit, scene_id: int, im_id: int, cache: dict) -> float:
    if "root" not in cache:
        cam = split.root / "camera.json"
        cache["root"] = json.loads(cam.read_text()).get("width") if cam.is_file() else None
    if cache["root"]:
        return float(cache["root"])
    return float(read_rgb(split.scene(scene_id).rgb_path(im_id)).shape[1])


def ground_truth_targets(bop: BopSplit, targets_file=None, min_visib_fract: float | None = MIN_VISIB_FRACT,
                         obj_ids=None, min_px_visib: int = MIN_PX_VISIB) -> list[Target]:
    """Returns the split's ground-truth instances that are scored (model.crops.extract_crops' selection)."""
    return [t for t in bop.targets(obj_ids=obj_ids, min_visib_fract=min_visib_fract, targets_file=targets_file)
            if t.pose is not None and (t.info is None or t.info.px_count_visib >= min_px_visib)]


def evaluate_results(bop: BopSplit, targets: list[Target], results: list[PoseResult],
                     objects: dict[int, ObjectModel]) -> Evaluation:
    """Returns the metric records of ``results`` matched to the ground-truth instances ``targets``."""
    gts: dict[tuple, list] = defaultdict(list)
    for t in targets:
        gts[(t.scene_id, t.im_id, t.obj_id)].append(t)
    ests: dict[tuple, list[PoseResult]] = defaultdict(list)
    for r in results:
        ests[(r.scene_id, r.im_id, r.obj_id)].append(r)
    out = Evaluation(records=[])
    width_cache: dict = {}
    for key in sorted(gts):
        targets = gts[key]
        out.n_gt += len(targets)
        obj = objects.get(key[2])
        if obj is None:
            raise ValueError(f"object {key[2]} has no model; pass the models folder that has it")
        cands = sorted(ests.get(key, []), key=lambda r: -r.score)[:len(targets)]
        pairs = sorted(((add_or_adds_m(e.R, e.t_m, t.pose.R, t.pose.t_m, obj.points_m, obj.symmetric), i, j)
                        for i, e in enumerate(cands) for j, t in enumerate(targets)), key=lambda p: p[0])
        used_e, used_t = set(), set()
        cam = bop.scene(key[0]).camera(key[1])
        for _, i, j in pairs:
            if i in used_e or j in used_t:
                continue
            used_e.add(i)
            used_t.add(j)
            e, t = cands[i], targets[j]
            out.records.append(pose_error_record(e.R, e.t_m, t.pose.R, t.pose.t_m, obj,
                                                 None if t.info is None else t.info.visib_fract, cam.K,
                                                 _image_width(bop, key[0], key[1], width_cache)))
        missed = len(targets) - len(used_t)
        out.n_missed += missed
        if missed:
            out.missed_by_obj[key[2]] = out.missed_by_obj.get(key[2], 0) + missed
    out.n_extra_estimates = len(results) - len(out.records)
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


def run_evaluation(root, split: str, results_csv, models_dir=None, n_points: int = DEFAULT_N_POINTS,
                   targets_file=None, min_visib_fract: float | None = MIN_VISIB_FRACT, obj_ids=None,
                   min_px_visib: int = MIN_PX_VISIB) -> tuple[Evaluation, str]:
    """Returns (evaluation, markdown report) of a results CSV."""
    results = read_results_csv(results_csv)
    bop = BopSplit(root, split)
    targets = ground_truth_targets(bop, targets_file, min_visib_fract, obj_ids, min_px_visib)
    models_dir = Path(models_dir) if models_dir is not None else Path(root) / "models"
    objects = load_object_models(models_dir, n_points, seed=0, obj_ids=sorted({t.obj_id for t in targets}))
    ev = evaluate_results(bop, targets, results, objects)
    title = f"{results_csv} on `{split}` ({len(ev.records)} targets, N_Y = {n_points} model points)"
    return ev, report(ev, title)


def build_parser() -> argparse.ArgumentParser:
    from clients.batch import _Help

    ap = argparse.ArgumentParser(prog="python -m clients.evaluate", description=__doc__, formatter_class=_Help)
    ap.add_argument("--dataset", type=Path, required=True, help="BOP dataset root")
    ap.add_argument("--split", default="test", help="split folder with scene_gt.json")
    ap.add_argument("--results", type=Path, required=True, help="BOP results CSV")
    ap.add_argument("--models-dir", type=Path, default=None, help="BOP models folder (default DATASET/models)")
    ap.add_argument("--model-dir", type=Path, default=None,
                    help="the service's artefact folder: N_Y model points from its manifest")
    ap.add_argument("--n-points", type=int, default=None,
                    help=f"model points per object (default: the manifest's n_model, else {DEFAULT_N_POINTS})")
    ap.add_argument("--targets-file", type=Path, default=None, help="e.g. test_targets_bop19.json")
    ap.add_argument("--min-visib-fract", type=float, default=MIN_VISIB_FRACT,
                    help="ground-truth instances less visible than this are not scored (as model.evaluate)")
    ap.add_argument("--min-px-visib", type=int, default=MIN_PX_VISIB,
                    help="nor those with fewer visible pixels (as model.evaluate)")
    ap.add_argument("--obj-ids", type=lambda s: [int(x) for x in s.split(",") if x], default=None,
                    help="comma-separated object ids to score")
    ap.add_argument("--out-json", type=Path, default=None, help="also write the table and counts as JSON")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    n = model_points_n(args.model_dir, args.n_points)
    ev, text = run_evaluation(args.dataset, args.split, args.results, args.models_dir, n, args.targets_file,
                              args.min_visib_fract, args.obj_ids, args.min_px_visib)
    print(text, end="")
    if args.out_json is not None:
        table = summarize(ev.records) if ev.records else None
        args.out_json.write_text(json.dumps({
            "n_gt": ev.n_gt, "n_missed": ev.n_missed, "n_extra_estimates": ev.n_extra_estimates,
            "missed_by_obj": ev.missed_by_obj, "n_model_points": n,
            "mean": None if table is None else table.mean, "per_object": None if table is None else table.rows},
            indent=2, default=float))
    return 0 if ev.records else 1


if __name__ == "__main__":
    sys.exit(main())
