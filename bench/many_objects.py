"""Does training with many more objects make onboarding alone (no training) work on unseen meshes?

One point of the curve "objects seen in training -> ADD(-S) < 0.1 d of objects never seen": picks
``--objects`` N meshes of ``pybullet_data/random_urdfs`` (scaled by their URDF's scale to mm, as
uniform-grey OBJ; the ``--held-out`` ids are never picked), fine-tunes the demo model on them and
the demo objects with ``dclpose objects train`` (a fixed ``--steps`` budget; its own test splits
are kept tiny: they are not what this measures), then exports the fine-tuned weights with the
features of *other* meshes it never saw (the models of ``--eval-data``, e.g. the four-object run's
dataset: its new objects 9-12 are random_urdfs 000, 004, 010, 019) and scores them on that
dataset's held-out test splits, network + ICP as served. ``--objects 0`` scores the init weights
(the demo model) the same way: the curve's first point.

Usage:
    python bench/many_objects.py --objects 96 --steps 1500 --out runs/many96 --eval-data runs/own4b/data
    python bench/many_objects.py --table runs/many0 runs/many96     # the curve so far
    python bench/many_objects.py --write-held-out /work/own4        # the four-object run's meshes

Every stage resumes (the pipeline's state.json; each evaluated split is kept). Each run writes
``result.json``; ``--table`` prints them side by side.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dclpose.objects.pipeline import DEFAULT_INIT, TEST_SPLITS, evaluate_split, make_config, run_pipeline  # noqa: E402

HELD_OUT = (0, 4, 10, 19)  # the four-object run's meshes (docs/OWN_OBJECTS.md)
UNSEEN_IDS = (9, 10, 11, 12)  # their ids in that run's dataset


def random_urdfs_dir() -> Path:
    import pybullet_data

    return Path(pybullet_data.getDataPath()) / "random_urdfs"


def write_mesh(i: int, dest: Path) -> Path:
    """random_urdfs mesh ``i`` scaled by its URDF's scale to millimetres, as a uniform-grey OBJ in ``dest``."""
    root = random_urdfs_dir()
    dest.mkdir(parents=True, exist_ok=True)
    out = dest / f"urdf{i:03d}.obj"
    if out.is_file():
        return out
    urdf = (root / f"{i:03d}" / f"{i:03d}.urdf").read_text()
    m = re.search(r'scale="([\d.eE+-]+) ([\d.eE+-]+) ([\d.eE+-]+)"', urdf)
    scale = np.array([float(x) for x in m.groups()]) if m else np.ones(3)
    lines = []
    for line in (root / f"{i:03d}" / f"{i:03d}.obj").read_text().splitlines():
        if line.startswith("v "):
            v = np.array([float(x) for x in line.split()[1:4]]) * scale * 1000.0  # m -> mm
            lines.append(f"v {v[0]:.4f} {v[1]:.4f} {v[2]:.4f}")
        elif line.startswith(("f ", "o ", "g ")):
            lines.append(line)
    tmp = out.with_suffix(".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(out)
    return out


def write_meshes(n: int, held_out, dest: Path, seed: int = 0) -> list[int]:
    """Writes N random_urdfs meshes (ids drawn without the held-out ones) as mm OBJ; returns the ids."""
    root = random_urdfs_dir()
    pool = [i for i in range(len(list(root.iterdir()))) if i not in set(held_out) and (root / f"{i:03d}").is_dir()]
    ids = sorted(np.random.default_rng(seed).choice(pool, size=n, replace=False).tolist()) if n else []
    dest.mkdir(parents=True, exist_ok=True)
    for i in ids:
        write_mesh(i, dest)
    return ids


def _pct(v: float | None) -> str:
    """One decimal, or '-' for a split without such targets."""
    return "-" if v is None else f"{v:.1f}"


def onboarded_eval(ckpt: Path, eval_data: Path, out: Path, threads: int) -> dict:
    """Exports ``ckpt`` with eval_data's models (features only: never trained on) and scores it."""
    from dclpose.export.pipeline import export_artifacts

    art = out / "artifacts_unseen"
    if not (art / "manifest.json").is_file():
        export_artifacts(
            ckpt, eval_data / "models", art, name="many-objects-onboarded", threads=threads, overwrite=True
        )
    res = {}
    for split in TEST_SPLITS:
        t = time.perf_counter()
        s = evaluate_split(eval_data, split, art, out / "eval_unseen" / split, True, threads)
        per = {int(r["obj_id"]): float(r["add_s_lt_0_1d"]) for r in s.get("per_object", [])}
        unseen = [per[i] for i in UNSEEN_IDS if i in per]
        demo = [v for k, v in per.items() if k not in UNSEEN_IDS]
        res[split] = {
            "unseen_mean": float(np.mean(unseen)) if unseen else None,
            "unseen_per_object": {i: per.get(i) for i in UNSEEN_IDS},
            "demo_mean": float(np.mean(demo)) if demo else None,
        }
        print(
            f"{split}: unseen {_pct(res[split]['unseen_mean'])} %, demo {_pct(res[split]['demo_mean'])} % "
            f"({time.perf_counter() - t:.0f} s)",
            flush=True,
        )
    return res


def table(dirs: list[Path]) -> str:
    rows = [json.loads((d / "result.json").read_text()) for d in dirs if (d / "result.json").is_file()]
    rows.sort(key=lambda r: r["objects"])
    head = "| objects in training | steps | fine-tune (min) | " + " | ".join(f"unseen, {s}" for s in TEST_SPLITS)
    head += " | unseen, per object (test) | demo objects (test) |"
    lines = [head, "|" + "---:|" * (5 + len(TEST_SPLITS))]
    for r in rows:
        e = r["eval"]
        per = ", ".join(f"{v:.0f}" if v is not None else "-" for v in e["test"]["unseen_per_object"].values())
        lines.append(
            f"| {r['objects']} | {r.get('steps') or '-'} | {r.get('train_min') or '-'} | "
            + " | ".join(_pct(e[s]["unseen_mean"]) for s in TEST_SPLITS)
            + f" | {per} | {_pct(e['test']['demo_mean'])} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--objects", type=int, help="random_urdfs meshes to train with (0: the init weights alone)")
    ap.add_argument("--steps", type=int, default=1500, help="fine-tune steps of batch 16")
    ap.add_argument("--max-minutes", type=float, default=30.0, help="fine-tune wall-time budget")
    ap.add_argument("--held-out", type=int, nargs="+", default=list(HELD_OUT), help="random_urdfs ids never picked")
    ap.add_argument("--eval-data", type=Path, help="dataset whose objects 9-12 are the unseen meshes")
    ap.add_argument("--init", type=Path, default=DEFAULT_INIT)
    ap.add_argument("--new-per-scene", type=int, default=6)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--table", type=Path, nargs="+", help="print the curve of these run folders and stop")
    ap.add_argument(
        "--write-held-out", type=Path, metavar="DIR", help="write the --held-out meshes (mm OBJ) into DIR and stop"
    )
    args = ap.parse_args(argv)
    if args.write_held_out:
        for i in args.held_out:
            print(write_mesh(i, args.write_held_out))
        return 0
    if args.table:
        print(table(args.table))
        return 0
    if args.objects is None or args.out is None or args.eval_data is None:
        ap.error("--objects, --out and --eval-data are needed (or --table)")
    import os

    threads = args.threads or len(os.sched_getaffinity(0))
    args.out.mkdir(parents=True, exist_ok=True)
    result = {"objects": args.objects, "init": str(args.init), "eval_data": str(args.eval_data)}
    if args.objects == 0:
        ckpt = args.init
    else:
        ids = write_meshes(args.objects, args.held_out, args.out / "meshes", args.seed)
        cfg = make_config(
            args.out / "meshes",
            args.out / "run",
            "mm",
            "demo",
            init=args.init,
            steps=args.steps,
            max_minutes=args.max_minutes,
            new_per_scene=args.new_per_scene,
            test_scenes=1,
            seed=args.seed,
            threads=threads,
            stop_after="export",
            progress=False,
        )
        run_pipeline(cfg, argv=sys.argv[1:] if argv is None else argv)
        state = json.loads((args.out / "run" / "state.json").read_text())
        train = state["stages"]["train"]
        result.update(
            random_urdfs_ids=ids,
            steps=train["result"]["steps"] if "result" in train else args.steps,
            train_min=round(train["seconds"] / 60.0, 1),
        )
        ckpt = args.out / "run" / "train" / "best.pt"
    result["eval"] = onboarded_eval(ckpt, args.eval_data, args.out, threads)
    (args.out / "result.json").write_text(json.dumps(result, indent=2))
    print(table([args.out]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
