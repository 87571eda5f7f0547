"""Bring your own objects: meshes -> checked, rendered, fine-tuned, evaluated and exported (docs/OWN_OBJECTS.md).

Usage:
    dclpose objects train MESHES_DIR --unit mm --out runs/my_objects
    dclpose objects train MESHES_DIR --unit mm --out runs/my_objects --stop-after symmetries   # check first
    dclpose objects train MESHES_DIR --unit mm --out runs/my_objects            # the same again: resumes
    dclpose objects train MESHES_DIR --unit mm --out runs/my_objects --from-stage train --steps 6000
    dclpose objects status runs/my_objects
    dclpose serve --model-dir runs/my_objects/artifacts

Stages (each one's wall time and settings go to <out>/state.json; a rerun skips the finished ones
and resumes the interrupted one): meshes, symmetries, dataset, render, baseline, train, export,
evaluate, report (<out>/report.md). MESHES_DIR holds PLY, OBJ (+ MTL, textures), STL, glTF or GLB
files (or one subfolder per object) and optionally symmetries.json (docs/OWN_OBJECTS.md).

Defaults (--preset demo) are sized for about 4 objects on 2 CPU cores: 120 + 30 training scenes x 8
frames, 4 x 16 held-out scenes x 5 frames, 3000 fine-tuning steps within --max-minutes 35.
--preset tiny makes every size tiny (the tests).
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

from dclpose.core.cli import parser_from_doc


def _pair(kind):
    def parse(text: str):
        parts = text.replace("x", ",").split(",")
        if len(parts) != 2:
            raise ValueError(text)
        return tuple(kind(p) for p in parts)

    parse.__name__ = f"{kind.__name__} pair"
    return parse


def build_parser():
    from dclpose.objects.pipeline import FREEZES, PRESETS, STAGES

    ap = parser_from_doc("dclpose objects", __doc__)
    sub = ap.add_subparsers(dest="command", required=True, metavar="{train,status}")
    tr = sub.add_parser(
        "train",
        help="run (or resume) the whole pipeline",
        description="Run or resume every stage: " + ", ".join(STAGES) + ".",
    )
    tr.add_argument("meshes_dir", type=Path, metavar="MESHES_DIR", help="folder of mesh files (+ symmetries.json)")
    tr.add_argument("--unit", required=True, choices=("mm", "m"), help="unit of the meshes' coordinates")
    tr.add_argument("--out", type=Path, required=True, help="run folder (state.json, data/, artifacts/, report.md)")
    tr.add_argument("--preset", default="demo", choices=sorted(PRESETS), help="sizes and model (tiny: tests)")
    tr.add_argument(
        "--init",
        default=None,
        help="weights to fine-tune from (default: checkpoints/demo/model.pt for --preset demo; 'none': from scratch)",
    )
    g = tr.add_argument_group("stages")
    g.add_argument("--from-stage", choices=STAGES, default=None, help="redo this stage and every one after it")
    g.add_argument("--stop-after", choices=STAGES, default=None, help="stop after this stage (e.g. symmetries)")
    g.add_argument("--skip-broken", action="store_true", default=None, help="go on without the meshes that fail")
    g.add_argument(
        "--sym-max-error",
        type=float,
        default=None,
        help="bound of a proposed symmetry: surface moved by at most this fraction of the diameter (0.03)",
    )
    d = tr.add_argument_group("data (defaults: the preset's)")
    d.add_argument("--demo-objects", type=int, nargs="+", default=None, metavar="ID", help="demo objects kept (1-8)")
    d.add_argument("--train-scenes", type=int, default=None, help="mixed training scenes (200)")
    d.add_argument("--train-cam-scenes", type=int, default=None, help="training scenes with other cameras (30)")
    d.add_argument(
        "--replay-scenes", type=int, default=None, help="training scenes of demo objects only, against forgetting (120)"
    )
    d.add_argument(
        "--replay-per-scene",
        type=_pair(int),
        default=None,
        metavar="MIN,MAX",
        help="demo objects per replay scene (3,6)",
    )
    d.add_argument("--val-scenes", type=int, default=None, help="validation scenes (4)")
    d.add_argument("--test-scenes", type=int, default=None, help="scenes of each of the 4 test splits (16)")
    d.add_argument("--frames-per-scene", type=int, default=None, help="views per training scene (8)")
    d.add_argument("--test-frames-per-scene", type=int, default=None, help="views per val / test scene (5)")
    d.add_argument("--size", type=_pair(int), default=None, metavar="WxH", help="image size (640x480)")
    d.add_argument("--new-per-scene", type=int, default=None, help="new objects per scene (4; all if fewer)")
    d.add_argument("--demo-per-scene", type=_pair(int), default=None, metavar="MIN,MAX", help="demo objects (1,3)")
    d.add_argument("--distractors", type=_pair(int), default=None, metavar="MIN,MAX", help="clutter (0,3)")
    d.add_argument("--seed", type=int, default=None, help="base seed (0)")
    t = tr.add_argument_group("fine-tune (defaults: the preset's)")
    t.add_argument("--steps", type=int, default=None, help="schedule length in steps (5000)")
    t.add_argument("--max-minutes", type=float, default=None, help="training time budget, minutes (58)")
    t.add_argument("--batch-size", type=int, default=None, help="(16)")
    t.add_argument("--lr", type=float, default=None, help="Adam learning rate (5e-4)")
    t.add_argument("--warmup-steps", type=int, default=None, help="(100)")
    t.add_argument("--val-every", type=int, default=None, help="steps between validations and last.pt (500)")
    t.add_argument("--val-samples", type=int, default=None, help="validation targets (150)")
    t.add_argument("--bf16", action="store_true", default=None, help="bf16 (default on AMX / AVX512-BF16)")
    t.add_argument("--no-bf16", dest="bf16", action="store_false", help="fp32 training (default elsewhere)")
    t.add_argument(
        "--freeze",
        choices=FREEZES,
        default=None,
        help="keep part of the network as the init has it, for cheaper steps (model_backbone with an init; "
        "none from scratch)",
    )
    t.add_argument(
        "--refine-iters",
        type=int,
        default=None,
        help="DCL-Net refinement iterations of the fine-tuned model: trained, validated and served with "
        "this many, 1 up to the init's (1 with an init; fewer make a step cheaper; the demo weights have 2); "
        "from scratch any number (the network's: 2)",
    )
    t.add_argument("--use", choices=("best", "last"), default=None, help="checkpoint exported (best: validation)")
    e = tr.add_argument_group("evaluation, export and session")
    e.add_argument("--no-icp", dest="icp", action="store_false", default=None, help="score the network alone")
    e.add_argument(
        "--hypotheses",
        choices=("auto", "always", "off"),
        default=None,
        help="the rotation search after the ICP in the evaluations (POSE_HYPOTHESES; default auto, as served)",
    )
    e.add_argument("--workers", type=int, default=None, help="render processes (default: usable CPUs)")
    e.add_argument("--threads", type=int, default=None, help="torch / onnxruntime threads (default: usable CPUs)")
    e.add_argument("--no-progress", dest="progress", action="store_false", default=None, help="no progress bars")

    st = sub.add_parser("status", help="print the stages of a run folder")
    st.add_argument("out", type=Path, metavar="OUT", help="the run folder (--out of objects train)")
    return ap


def _status(out: Path) -> int:
    from dclpose.objects.pipeline import STAGES, _fmt_s

    path = out / "state.json"
    if not path.is_file():
        print(f"{path}: no such file (not a run folder?)", file=sys.stderr)
        return 2
    state = json.loads(path.read_text())
    stages = state.get("stages", {})
    print(f"{out}: {len(state.get('sessions', []))} session(s)")
    for name in STAGES:
        st = stages.get(name)
        status = "not run" if st is None else st.get("status")
        print(f"  {name:<11} {status:<8} {_fmt_s((st or {}).get('seconds')) if st else ''}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "status":
        return _status(args.out)
    from dclpose.objects.pipeline import PipelineError, make_config, run_pipeline

    logging.basicConfig(level=logging.WARNING, format="%(message)s", stream=sys.stdout)
    given = {
        k: getattr(args, k)
        for k in (
            "init train_scenes train_cam_scenes replay_scenes replay_per_scene val_scenes test_scenes frames_per_scene "
            "test_frames_per_scene "
            "new_per_scene demo_per_scene distractors seed steps max_minutes batch_size lr warmup_steps val_every "
            "val_samples bf16 freeze refine_iters use icp hypotheses workers threads progress from_stage stop_after "
            "skip_broken sym_max_error"
        ).split()
    }
    if args.demo_objects is not None:
        given["demo_objects"] = tuple(args.demo_objects)
    if args.size is not None:
        given["width"], given["height"] = args.size
    try:
        cfg = make_config(args.meshes_dir, args.out, args.unit, args.preset, **given)
        result = run_pipeline(cfg, argv=sys.argv[1:] if argv is None else argv)
    except PipelineError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\ninterrupted: rerun the same command to resume (state in {args.out / 'state.json'})", file=sys.stderr)
        return 130
    if result.ran and result.ran[-1] == "report":
        print(f"report: {args.out / 'report.md'}; serve: dclpose serve --model-dir {args.out / 'artifacts'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
