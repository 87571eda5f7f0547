"""Evaluate a DCL-Net checkpoint on a BOP split: per-object tables, visibility breakdown, BOP CSV.

Usage:
    python -m dclpose.model.evaluate --checkpoint runs/demo/best.pt --data data/demo --split test \\
        --out runs/demo/eval_test

Writes into --out: metrics.md (tables with units), metrics.json (the same numbers and the
settings), results.csv (BOP results format: scene_id,im_id,obj_id,score,R,t,time). Every metric
comes from `dclpose.core.metrics`; nothing is re-implemented here.

--icp refines every pose with the service's ICP (`dclpose.core.icp.refine_pose`, each object's model
built from its mesh in <data>/models as the service builds it) from the observed points the network
saw; the main tables and results.csv are then network + ICP, and metrics.md/json add the network
alone on the same targets and what the ICP did (applied, why not, how far it moved, ms per target).
With --icp the rotation search after the ICP (``dclpose.core.hypotheses``) runs as the service runs
it (--hypotheses, default the service's "auto"); --unseen-objects names the objects the network was
not trained on (the service's onboarded ones), whose searches verify more poses.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from dclpose.core.bop.results import PoseResult, write_results_csv
from dclpose.core.hypotheses import HypothesisPolicy
from dclpose.core.metrics import SummaryTable, format_markdown, summarize
from dclpose.core.objects import load_object_models
from dclpose.model.checkpoint import load_model_checkpoint
from dclpose.model.crops import load_or_build_crops
from dclpose.model.dataset import PoseDataset
from dclpose.model.predict import IcpEval, PosePredictor, build_icp_models, evaluate_dataset

VISIB_BUCKETS = ((0.0, 0.3), (0.3, 0.6), (0.6, 0.9), (0.9, 1.01))


def visibility_breakdown(records: list) -> list[dict]:
    """Returns one 'mean over objects' row per visib_fract bucket that has records."""
    rows = []
    for lo, hi in VISIB_BUCKETS:
        sub = [r for r in records if r.visib_fract is not None and lo <= r.visib_fract < hi]
        if sub:
            mean = dict(summarize(sub).mean)
            mean["obj_id"] = f"visib {lo:.1f}-{min(hi, 1.0):.1f}"
            rows.append(mean)
    return rows


def tables_markdown(table: SummaryTable, by_visibility: list[dict]) -> list[str]:
    """metrics.md's per-object table, then the by-visibility one (``visibility_breakdown``'s rows), as lines."""
    vis = SummaryTable(columns=table.columns, rows=by_visibility, mean=table.mean)
    heading = "## By visibility (visib_fract buckets; mean over objects, last row all)"
    return [format_markdown(table), "", heading, "", format_markdown(vis), ""]


def bop_results(preds: list[dict]) -> list[PoseResult]:
    """Returns BOP result rows; `time` is the image's total inference time, as BOP defines it."""
    per_image: dict[tuple[int, int], float] = {}
    for p in preds:
        key = (p["scene_id"], p["im_id"])
        per_image[key] = per_image.get(key, 0.0) + p["time_s"]
    keys = ("scene_id", "im_id", "obj_id", "score", "R", "t_m")
    return [PoseResult(**{k: p[k] for k in keys}, time_s=per_image[(p["scene_id"], p["im_id"])]) for p in preds]


def evaluate_checkpoint(
    checkpoint: Path | None,
    data: Path,
    split: str,
    refine_iters: int | None = None,
    max_samples: int | None = None,
    bf16: bool = False,
    min_visib_fract: float = 0.1,
    artifacts: Path | None = None,
    precision: str = "fp32",
    threads: int = 1,
    pose_head: str | None = None,
    icp: bool = False,
    icp_iterations: int | None = None,
    backend: str = "onnxruntime",
    hypotheses: str | HypothesisPolicy = "auto",
    unseen_objects: frozenset[int] = frozenset(),
    hypothesis_refine: int | None = None,
    hypothesis_fit_refined: float | None = None,
    hypothesis_turn_deg: float | None = None,
):
    """Returns (summary dict, records, predictions) of a checkpoint (torch) or artefacts (onnxruntime).

    With icp, the records and predictions are network + ICP and the summary has ``icp`` (what it
    did) and ``network_only`` (the network's own tables on the same targets).
    """
    if artifacts is not None:
        from dclpose.model.config import DCLConfig
        from dclpose.model.predict import OnnxPosePredictor

        onnx_net = OnnxPosePredictor(artifacts, precision, threads, backend)  # refine_iters: the manifest's
        cfg = DCLConfig.from_dict(onnx_net.manifest.config)
        net: PosePredictor = onnx_net
        source = f"{artifacts} ({onnx_net.network.backend}, {onnx_net.network.precision})"
    else:
        if checkpoint is None:
            raise ValueError("evaluate_checkpoint needs a checkpoint or artifacts")
        net, cfg, _ = load_model_checkpoint(checkpoint, pose_head=pose_head)
        source = str(checkpoint)
    if refine_iters is not None and artifacts is None:
        if refine_iters > cfg.refine_iters:
            raise ValueError(f"the checkpoint has {cfg.refine_iters} refinement iterations, asked for {refine_iters}")
        net.refine_iters = refine_iters
    objects = load_object_models(data / "models", cfg.n_model, seed=0)
    crops = load_or_build_crops(data, split, min_visib_fract=min_visib_fract)
    dataset = PoseDataset(crops, objects, cfg.n_obs, seed=123)
    icp_eval = None
    if icp:
        from dclpose.core.icp import IcpParams

        t_b = time.perf_counter()
        models = build_icp_models(data / "models", objects)
        params = IcpParams() if icp_iterations is None else IcpParams(max_iterations=icp_iterations)
        policy = None
        if isinstance(hypotheses, HypothesisPolicy):  # a policy of its own (bench/hypotheses_ab.py)
            policy = hypotheses
        elif hypotheses != "off":  # as the service runs it; hypothesis_refine: POSE_HYPOTHESIS_REFINE
            policy = HypothesisPolicy(hypotheses).refining(hypothesis_refine)
            if hypothesis_fit_refined is not None:  # POSE_HYPOTHESIS_FIT_REFINED
                policy = replace(policy, min_fit_refined=float(hypothesis_fit_refined))
            if hypothesis_turn_deg is not None:  # POSE_HYPOTHESIS_TURN_DEG
                policy = replace(policy, min_turn_deg=float(hypothesis_turn_deg))
        icp_eval = IcpEval(models, params, policy, frozenset(int(i) for i in unseen_objects))
        build_s = time.perf_counter() - t_b
    t0 = time.perf_counter()
    records, preds = evaluate_dataset(net, dataset, objects, max_samples=max_samples, autocast_bf16=bf16, icp=icp_eval)
    table = summarize(records)
    cd = {
        k: float(np.mean([p[k] for p in preds if k in p]))
        for k in ("cd_obs_in_object_m", "cd_model_in_camera_m")
        if any(k in p for p in preds)
    }
    summary = {
        "checkpoint": source,
        "split": split,
        "n_targets": len(records),
        "refine_iters": net.refine_iters,
        "bf16": bf16,
        "seconds": round(time.perf_counter() - t0, 1),
        "mean": table.mean,
        "per_object": table.rows,
        "by_visibility": visibility_breakdown(records),
        "chamfer_mean_m": cd,
        "model_config": cfg.to_dict(),
    }
    if icp_eval is not None:
        net_table = summarize(icp_eval.records_net)
        summary["icp"] = {**icp_eval.summary(), "models_build_s": round(build_s, 2)}
        summary["network_only"] = {
            "mean": net_table.mean,
            "per_object": net_table.rows,
            "by_visibility": visibility_breakdown(icp_eval.records_net),
        }
    return summary, records, preds


def write_outputs(out: Path, summary: dict, records: list, preds: list) -> None:
    out.mkdir(parents=True, exist_ok=True)
    table = summarize(records)
    cd = summary["chamfer_mean_m"]
    icp = summary.get("icp")
    md = [
        f"# {summary['checkpoint']} on `{summary['split']}` ({summary['n_targets']} targets, "
        f"{summary['refine_iters']} refinement iterations{', then ICP' if icp else ''})",
        "",
        *tables_markdown(table, summary["by_visibility"]),
    ]
    if icp:
        net = summary["network_only"]
        net_table = table.__class__(columns=table.columns, rows=net["per_object"], mean=net["mean"])
        reasons = ", ".join(f"{k} {v}" for k, v in sorted(icp["not_applied"].items())) or "none"
        md += [
            "## The network alone, same targets (before ICP)",
            "",
            format_markdown(net_table),
            "",
            "## ICP (dclpose.core.icp.refine_pose, as served)",
            "",
            f"applied to {icp['applied']} of {icp['targets']} targets ({100 * icp['applied_fraction']:.1f} %); "
            f"not applied: {reasons}; applied ones moved {icp['moved_mm_mean']:.2f} mm / "
            f"{icp['moved_deg_mean']:.2f} deg on average; {icp['iterations_mean']:.1f} iterations; "
            f"{icp['ms_median']:.2f} ms median, {icp['ms_mean']:.2f} ms mean per target "
            f"(included in `time`); models built in {icp['models_build_s']:.1f} s.",
            "",
        ]
        hyp = icp.get("hypotheses")
        if hyp:
            md += [
                "## Rotation search after the ICP (dclpose.core.hypotheses, as served)",
                "",
                f"mode {hyp['mode']} (below fit {hyp['min_fit']:g}); searched {hyp['searched']} of "
                f"{icp['targets']} targets, answered a different rotation for {hyp['improved']}; "
                f"{hyp['ms_mean_per_search']:.1f} ms per search, {hyp['ms_mean_per_target']:.2f} ms mean per "
                f"target (included in `time`); objects treated as unseen: {hyp['unseen_objects'] or 'none'}.",
                "",
            ]
    if cd:
        md += [
            "## Reconstructions (Chamfer distance, mean over targets)",
            "",
            "| P~Xo vs GT (mm) | P~Yc vs GT (mm) |",
            "|---:|---:|",
            f"| {1000 * cd.get('cd_obs_in_object_m', float('nan')):.2f} | "
            f"{1000 * cd.get('cd_model_in_camera_m', float('nan')):.2f} |",
            "",
        ]
    (out / "metrics.md").write_text("\n".join(md))
    (out / "metrics.json").write_text(json.dumps(summary, indent=2, default=float))
    write_results_csv(out / "results.csv", bop_results(preds))


def checkpoint_command(checkpoint: Path, data: Path, split: str, out: Path, *extra: str) -> list[str]:
    """The command line that evaluates ``checkpoint`` on ``data``'s ``split`` into ``out``, then the ``extra`` flags."""
    return [
        *(sys.executable, "-m", "dclpose.model.evaluate", "--checkpoint", str(checkpoint)),
        *("--data", str(data), "--split", split, "--out", str(out), *extra),
    ]


def _ids(text: str, ap: argparse.ArgumentParser) -> frozenset[int]:
    try:
        return frozenset(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        ap.error(f"--unseen-objects must be comma-separated integers, got {text!r}")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        prog="python -m dclpose.model.evaluate",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", type=Path, help="a torch checkpoint (evaluated in torch)")
    src.add_argument("--artifacts", type=Path, help="an exported artefact folder (evaluated as the service runs it)")
    ap.add_argument(
        "--precision",
        "--variant",
        dest="precision",
        default="fp32",
        choices=("auto", "fp32", "bf16", "int8"),
        help="the artefacts' pose graph precision (int8: the exported int8 graph; bf16: openvino only)",
    )
    ap.add_argument(
        "--backend",
        default="onnxruntime",
        choices=("auto", "onnxruntime", "openvino"),
        help="inference backend of the artefacts' pose graph",
    )
    ap.add_argument("--data", type=Path, required=True, help="BOP dataset root")
    ap.add_argument("--split", default="test")
    ap.add_argument("--out", type=Path, required=True, help="folder for metrics.md/json and results.csv")
    ap.add_argument("--refine-iters", type=int, default=None, help="use fewer refinement iterations than trained")
    ap.add_argument("--max-samples", type=int, default=None, help="evaluate an evenly spaced subset")
    ap.add_argument("--min-visib-fract", type=float, default=0.1, help="skip targets less visible than this")
    ap.add_argument(
        "--pose-head",
        choices=("direct", "lsq"),
        default=None,
        help="replace the trained pose head: lsq = confidence-weighted Kabsch on the network's own "
        "FDA correspondences (torch only; default: the checkpoint's head)",
    )
    ap.add_argument("--bf16", action="store_true", help="bfloat16 autocast (torch only)")
    ap.add_argument(
        "--icp", action="store_true", help="refine every pose with the service's ICP (dclpose.core.icp) and report both"
    )
    ap.add_argument("--icp-iterations", type=int, default=None, help="ICP iteration budget (default: the service's)")
    ap.add_argument(
        "--hypotheses",
        choices=("auto", "always", "off"),
        default="auto",
        help="with --icp: the rotation search after it (POSE_HYPOTHESES; auto: below fit 0.95)",
    )
    ap.add_argument(
        "--hypothesis-refine",
        type=int,
        default=None,
        help="seeds refined (coarse) per search (POSE_HYPOTHESIS_REFINE; default 48)",
    )
    ap.add_argument(
        "--hypothesis-fit-refined",
        type=float,
        default=None,
        help="the fit below which a trained object's ICP-refined pose (turned less than "
        "--hypothesis-turn-deg) is searched (POSE_HYPOTHESIS_FIT_REFINED; 0.95 = the rule before 2026-12-24)",
    )
    ap.add_argument(
        "--hypothesis-turn-deg",
        type=float,
        default=None,
        help="the ICP turn from which the search's main bar applies again (POSE_HYPOTHESIS_TURN_DEG)",
    )
    ap.add_argument(
        "--unseen-objects",
        default="",
        help="comma-separated object ids the network was not trained on (searched as the service "
        "searches onboarded objects)",
    )
    ap.add_argument("--threads", type=int, default=None, help="CPU threads (default: all usable)")
    args = ap.parse_args(argv)
    if args.pose_head and args.artifacts:
        ap.error("--pose-head needs --checkpoint (the lsq head has no ONNX export)")
    torch.set_num_threads(args.threads or len(os.sched_getaffinity(0)))
    summary, records, preds = evaluate_checkpoint(
        args.checkpoint,
        args.data,
        args.split,
        args.refine_iters,
        args.max_samples,
        args.bf16,
        args.min_visib_fract,
        args.artifacts,
        args.precision,
        args.threads or 1,
        args.pose_head,
        args.icp,
        args.icp_iterations,
        backend=args.backend,
        hypotheses=args.hypotheses,
        unseen_objects=_ids(args.unseen_objects, ap),
        hypothesis_refine=args.hypothesis_refine,
        hypothesis_fit_refined=args.hypothesis_fit_refined,
        hypothesis_turn_deg=args.hypothesis_turn_deg,
    )
    write_outputs(args.out, summary, records, preds)
    print((args.out / "metrics.md").read_text())


if __name__ == "__main__":
    main()
