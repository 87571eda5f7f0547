"""Renders held-out *tuning* splits into a ``dclpose objects train`` run's dataset: scenes made like
its test splits (the same objects per scene, sizes and realistic variants) but with seeds of their
own, so settings can be chosen on them and the test splits stay unseen by the choice.

Usage:
    python bench/tune_splits.py --run runs/own4c [--scenes 16] [--seed 500] [--splits tune tune_masks]

Each split ``tune*`` is rendered as the test split it is named after (``tune`` as ``test``,
``tune_noisy`` / ``tune_masks`` / ``tune_cam`` as ``test_noisy`` / ``test_masks`` / ``test_cam``) from the
run's recorded settings (``state.json``), into ``<run>/data/<split>/``. A scene already rendered is
kept. For the demo dataset, ``python -m dclpose.synth.cli --split tune_masks --seed 21 ...`` does the
same (docs/OWN_OBJECTS.md).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, fields
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

AS_TEST = {"tune": "test", "tune_noisy": "test_noisy", "tune_masks": "test_masks", "tune_cam": "test_cam"}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, required=True, help="a dclpose objects train output folder")
    ap.add_argument("--scenes", type=int, default=16, help="scenes per split")
    ap.add_argument("--seed", type=int, default=500, help="base seed (the test splits' are 0-based: keep it apart)")
    ap.add_argument("--splits", nargs="+", default=["tune", "tune_masks"], choices=sorted(AS_TEST))
    args = ap.parse_args(argv)

    from dclpose.objects.pipeline import ObjectsConfig, _init_render_worker, _render_job, scene_objects, split_plan

    state = json.loads((args.run / "state.json").read_text())
    names = {f.name for f in fields(ObjectsConfig)}
    settings = {k: v for k, v in state["settings"].items() if k in names}
    for k, v in list(settings.items()):
        if isinstance(v, list):
            settings[k] = tuple(tuple(x) if isinstance(x, list) else x for x in v)
    cfg = ObjectsConfig(**settings)
    data = args.run / "data"
    new_ids = [int(o["obj_id"]) for o in json.loads((args.run / "meshes" / "summary.json").read_text())["objects"]]
    demo_ids = sorted(cfg.demo_objects)
    ids = sorted(set(new_ids) | set(demo_ids))
    plan = {s: (n, k, scfg) for s, n, k, scfg in split_plan(cfg)}
    _init_render_worker(str(data), ids)
    for i, split in enumerate(args.splits):
        _, frames, scfg = plan[AS_TEST[split]]
        seed = args.seed * 1000 + i
        (data / split).mkdir(parents=True, exist_ok=True)
        comp = {s: scene_objects(seed, split, s, new_ids, demo_ids, cfg) for s in range(args.scenes)}
        gen = {
            "split": split,
            "seed": seed,
            "as": AS_TEST[split],
            "n_scenes": args.scenes,
            "scene_objects": {str(k): v for k, v in comp.items()},
            "generator": "bench/tune_splits.py (dclpose.objects.pipeline's mixed scenes)",
            "config": asdict(scfg),
        }
        (data / split / "generation.json").write_text(json.dumps(gen, indent=2, default=str))
        t0, n_frames = time.perf_counter(), 0
        for s in range(args.scenes):
            if (data / split / f"{s:06d}" / "scene_gt_info.json").exists():
                continue
            n_frames += _render_job((split, s, seed, scfg, comp[s]))[1]
            print(
                f"{split}: scene {s + 1}/{args.scenes} ({n_frames} frames, {time.perf_counter() - t0:.0f} s)",
                flush=True,
            )
        print(f"{split}: {args.scenes} scenes as {AS_TEST[split]}, seed {seed}, {n_frames} frames rendered now")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
