"""Render a synthetic BOP dataset of the demo objects with pybullet's CPU renderer.

Usage:
    python -m dclpose.synth.cli --out data/demo --split train --scenes 300 --frames-per-scene 10
    python -m dclpose.synth.cli --out data/demo --split test --scenes 30 --frames-per-scene 5 --depth-noise
    python -m dclpose.synth.cli --out data/demo --split test_noisy --scenes 40 --frames-per-scene 5 --depth-noise sensor
    python -m dclpose.synth.cli --out data/demo --split test_masks --scenes 40 --frames-per-scene 5 --mask-noise
    python -m dclpose.synth.cli --out data/demo --split test_cam --scenes 40 --frames-per-scene 5 --camera-variety
    python -m dclpose.synth.cli --out data/demo --models-only    # rewrite models/ (dense) and models_sim/ only

Writes, under --out:
    models/obj_XXXXXX.ply (mm), models/models_info.json   the BOP models (written once)
    models_sim/                                            the same meshes as OBJ in metres (pybullet)
    camera.json, <split>/XXXXXX/...                        scenes in the BOP layout
    <split>/generation.json                                the exact settings of the split (and, with
                                                           --mask-noise / --camera-variety, its stats)
    <split>/XXXXXX/mask_visib_gt/                          with --mask-noise: the exact visible masks
                                                           (mask_visib/ then holds segmenter-like ones)

camera.json (one camera for the dataset) is not written for a --camera-variety split: its K, width
and height are per image in scene_camera.json ("cam_K", "width", "height").

Scenes are seeded by (seed, split name, scene id), so train and test never share a scene and a
rerun reproduces the same data. A scene is complete once its scene_gt_info.json exists; a rerun
skips complete scenes, so an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import time
import zlib
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from dclpose.core.bop.models import load_model
from dclpose.core.bop.scene import BopScene
from dclpose.core.imageio import read_mask
from dclpose.synth.masks import MaskNoise, bleed_fraction
from dclpose.synth.noise import DepthNoise
from dclpose.synth.objects import DEMO_OBJECTS, write_demo_models
from dclpose.synth.scenes import CameraVariety, SceneConfig, SimObject, render_scene

DEPTH_NOISE = {"none": None, "basic": DepthNoise(), "sensor": DepthNoise.sensor()}

_WORKER: dict = {}


def scene_seed(seed: int, split: str, scene_id: int) -> np.random.SeedSequence:
    """Returns the seed of one scene; distinct splits give distinct scenes."""
    return np.random.SeedSequence([seed, zlib.crc32(split.encode()), scene_id])


def _init_worker(root: str, cfg: SceneConfig, obj_ids: list[int]) -> None:
    models_dir = Path(root) / "models"
    meshes = {}
    for obj_id in obj_ids:
        # Silhouettes (mask/) from the coarse mesh the renderer draws (models_sim/obj_X/obj_X.ply),
        # not the dense BOP PLY of the same surface: same masks as before, 0.27 s less per frame.
        sim_dir = Path(root) / "models_sim" / f"obj_{obj_id:06d}"
        coarse = (sim_dir / f"obj_{obj_id:06d}.ply").is_file()
        mesh = load_model(sim_dir if coarse else models_dir, obj_id)  # vertices in metres
        obj_path = sim_dir / f"obj_{obj_id:06d}.obj"
        meshes[obj_id] = SimObject.from_mesh(obj_path, mesh.vertices, mesh.faces, mesh.colors)
    _WORKER.update(root=Path(root), cfg=cfg, meshes=meshes)


def _render_one(job: tuple[str, int, int]) -> tuple[int, float]:
    split, scene_id, seed = job
    t0 = time.perf_counter()
    scene_dir = _WORKER["root"] / split / f"{scene_id:06d}"
    n = render_scene(scene_dir, _WORKER["cfg"], _WORKER["meshes"], scene_seed(seed, split, scene_id))
    return n, time.perf_counter() - t0


def generate(
    out: Path,
    split: str,
    n_scenes: int,
    cfg: SceneConfig,
    seed: int = 0,
    workers: int | None = None,
    obj_ids: list[int] | None = None,
    first_scene: int = 0,
    progress: bool = True,
) -> dict:
    """Renders scenes first_scene .. first_scene + n_scenes - 1 of a split; returns a summary.

    Complete scenes (with scene_gt_info.json) are skipped.
    """
    out = Path(out)
    objects = tuple(o for o in DEMO_OBJECTS if obj_ids is None or o.obj_id in obj_ids)
    if not objects:
        raise ValueError(f"no demo object has an id in {obj_ids}")
    if not (out / "models" / "models_info.json").exists():
        write_demo_models(out, objects)
    ids = [o.obj_id for o in objects]
    (out / split).mkdir(parents=True, exist_ok=True)
    settings = {
        "split": split,
        "seed": seed,
        "n_scenes": n_scenes,
        "first_scene": first_scene,
        "obj_ids": ids,
        "config": asdict(cfg),
    }
    (out / split / "generation.json").write_text(json.dumps(settings, indent=2, default=str))
    if cfg.camera_variety is None:  # one camera for the dataset; a variety split has K per image only
        _write_camera_json(out, cfg)

    todo = [
        (split, s, seed)
        for s in range(first_scene, first_scene + n_scenes)
        if not (out / split / f"{s:06d}" / "scene_gt_info.json").exists()
    ]
    n_frames_todo = len(todo) * cfg.frames_per_scene
    workers = workers or min(len(os.sched_getaffinity(0)), max(1, len(todo)))
    t0 = time.perf_counter()
    bar = tqdm(total=n_frames_todo, unit="frame", desc=f"{split}", disable=not progress)
    if workers == 1 or len(todo) <= 1:
        _init_worker(str(out), cfg, ids)
        results = (_render_one(j) for j in todo)
        for n, _ in results:
            bar.update(n)
    else:
        ctx = mp.get_context("spawn")  # pybullet clients must not be forked mid-use
        with ctx.Pool(workers, initializer=_init_worker, initargs=(str(out), cfg, ids)) as pool:
            for n, _ in pool.imap_unordered(_render_one, todo):
                bar.update(n)
    bar.close()
    elapsed = time.perf_counter() - t0
    summary = {
        "split": split,
        "scenes_rendered": len(todo),
        "scenes_skipped": n_scenes - len(todo),
        "frames_rendered": n_frames_todo,
        "seconds": round(elapsed, 1),
        "workers": workers,
    }
    scene_dirs = [out / split / f"{s:06d}" for s in range(first_scene, first_scene + n_scenes)]
    stats = {}
    if cfg.mask_noise is not None:
        stats["mask_noise"] = mask_noise_stats(scene_dirs)
    if cfg.camera_variety is not None:
        stats["cameras"] = camera_stats(scene_dirs)
    if stats:
        settings["stats"] = stats
        (out / split / "generation.json").write_text(json.dumps(settings, indent=2, default=str))
        summary.update(stats)
    return summary


def mask_noise_stats(scene_dirs: list[Path], min_visib_fract: float = 0.1, min_px_visib: int = 100) -> dict:
    """Compares mask_visib (segmenter-like) with mask_visib_gt (exact) over the split's masks.

    bleed_fraction: per mask, the fraction of its pixels off the object (synth.masks.bleed_fraction),
    averaged over masks; missed_fraction: the fraction of the object's visible pixels the mask lacks.
    "scored" are the targets the evaluation scores (visib_fract >= 0.1 and >= 100 visible px).
    """
    rows = []  # (scored, bleed, missed, iou, n_off, n_mask)
    for d in scene_dirs:
        scene = BopScene(d)
        for im_id in scene.im_ids():
            for gt_idx, info in enumerate(scene.gt_info(im_id)):
                if info.px_count_visib == 0:
                    continue
                given = scene.mask_visib(im_id, gt_idx)
                true = read_mask(d / "mask_visib_gt" / f"{im_id:06d}_{gt_idx:06d}.png")
                inter = int((given & true).sum())
                rows.append(
                    (
                        info.visib_fract >= min_visib_fract and info.px_count_visib >= min_px_visib,
                        bleed_fraction(given, true),
                        1.0 - inter / int(true.sum()),
                        inter / int((given | true).sum()),
                        int((given & ~true).sum()),
                        int(given.sum()),
                    )
                )
    out: dict[str, dict[str, float]] = {}
    for name, sel in (("all_visible", [r for r in rows]), ("scored", [r for r in rows if r[0]])):
        if not sel:
            out[name] = {"masks": 0}
            continue
        a = np.array([r[1:] for r in sel], np.float64)
        out[name] = {
            "masks": len(sel),
            "bleed_fraction_mean": round(float(a[:, 0].mean()), 4),
            "bleed_fraction_median": round(float(np.median(a[:, 0])), 4),
            "bleed_fraction_pixels": round(float(a[:, 3].sum() / max(a[:, 4].sum(), 1)), 4),
            "missed_fraction_mean": round(float(a[:, 1].mean()), 4),
            "iou_mean": round(float(a[:, 2].mean()), 4),
            "masks_changed": round(float((a[:, 2] < 1.0).mean()), 4),
        }
    return out


def camera_stats(scene_dirs: list[Path]) -> dict:
    """Counts of image sizes and the range of focal lengths and principal points of a variety split."""
    sizes: dict[str, int] = {}
    f, dcx, dcy = [], [], []
    for d in scene_dirs:
        raw = json.loads((d / "scene_camera.json").read_text())
        for e in raw.values():
            W, H = int(e["width"]), int(e["height"])
            sizes[f"{W}x{H}"] = sizes.get(f"{W}x{H}", 0) + 1
            K = np.asarray(e["cam_K"], np.float64).reshape(3, 3)
            f.append(K[0, 0])
            dcx.append(K[0, 2] - W / 2.0)
            dcy.append(K[1, 2] - (H / 2.0 - 1.0))
    return {
        "images_by_size": dict(sorted(sizes.items())),
        "fx_px": [round(float(min(f)), 1), round(float(max(f)), 1)],
        "cx_shift_px": [round(float(min(dcx)), 1), round(float(max(dcx)), 1)],
        "cy_shift_px": [round(float(min(dcy)), 1), round(float(max(dcy)), 1)],
    }


def _write_camera_json(out: Path, cfg: SceneConfig) -> None:
    from dclpose.synth.render import PinholeCamera

    K = PinholeCamera(cfg.width, cfg.height, cfg.fov_v_deg, np.eye(3), np.zeros(3)).K
    cam = {
        "cx": K[0, 2],
        "cy": K[1, 2],
        "fx": K[0, 0],
        "fy": K[1, 1],
        "width": cfg.width,
        "height": cfg.height,
        "depth_scale": cfg.depth_scale_mm,
    }
    text = json.dumps(cam, indent=2)
    path = out / "camera.json"
    if not path.is_file() or path.read_text() != text:  # leave an identical file alone
        path.write_text(text)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m dclpose.synth.cli",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ap.add_argument("--out", type=Path, required=True, help="dataset root (BOP layout)")
    ap.add_argument("--split", default="train", help="split folder name, e.g. train or test")
    ap.add_argument("--scenes", type=int, default=10, help="number of scenes to render")
    ap.add_argument("--first-scene", type=int, default=0, help="id of the first scene")
    ap.add_argument("--frames-per-scene", type=int, default=10, help="camera views per scene")
    ap.add_argument("--width", type=int, default=640, help="image width, px")
    ap.add_argument("--height", type=int, default=480, help="image height, px")
    ap.add_argument("--fov", type=float, default=43.6, help="vertical field of view, degrees")
    ap.add_argument("--objects", type=int, nargs="+", default=None, help="object ids to use (default: all 8)")
    ap.add_argument("--objects-per-scene", type=int, nargs=2, default=(3, 6), metavar=("MIN", "MAX"))
    ap.add_argument(
        "--distractors",
        type=int,
        nargs=2,
        default=(0, 4),
        metavar=("MIN", "MAX"),
        help="unannotated clutter primitives per scene",
    )
    ap.add_argument(
        "--depth-noise",
        nargs="?",
        const="basic",
        default="none",
        choices=sorted(DEPTH_NOISE),
        help="basic (also the bare flag): axial noise and edge dropouts; sensor: also lateral "
        "jitter, holes on dark/specular spots, dropout blobs and disparity quantisation",
    )
    ap.add_argument(
        "--mask-noise",
        action="store_true",
        help="mask_visib/ gets segmenter-like masks (synth.masks.MaskNoise.segmenter(): erosion, bleed all "
        "round, on one side and onto touching objects, holes; ~6 %% of mask pixels off the "
        "object at 640x480); the exact ones go to mask_visib_gt/",
    )
    ap.add_argument(
        "--mask-bleed-px",
        type=int,
        default=MaskNoise.segmenter().max_bleed_px,
        help="with --mask-noise: the largest dilation / smear radius, px (blobs up to twice it)",
    )
    ap.add_argument(
        "--camera-variety",
        action="store_true",
        help="per scene: vertical FOV 40-70 deg, 640x480 or 1280x720, principal point off centre "
        "(up to 5 %% of the size), camera distance 0.3-1.5 m; overrides --width/--height/--fov",
    )
    ap.add_argument(
        "--camera-per-frame",
        action="store_true",
        help="with --camera-variety: draw the camera per frame instead of per scene",
    )
    ap.add_argument("--color-jitter", type=float, default=0.0, help="brightness/contrast/tint jitter strength, 0 = off")
    ap.add_argument("--seed", type=int, default=0, help="base seed")
    ap.add_argument("--workers", type=int, default=None, help="processes (default: usable CPUs)")
    ap.add_argument(
        "--models-only",
        action="store_true",
        help="only (re)write models/ and models_sim/ of --out (the objects of its models_info.json, "
        "or --objects), render nothing",
    )
    return ap


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    if args.models_only:
        from dclpose.synth.objects import rewrite_models

        print(json.dumps(rewrite_models(args.out, args.objects)))
        return
    if args.scenes < 1 or args.frames_per_scene < 1:
        raise SystemExit("--scenes and --frames-per-scene must be >= 1")
    if args.width < 16 or args.height < 16:
        raise SystemExit("--width and --height must be >= 16 px")
    cfg = replace(
        SceneConfig(),
        width=args.width,
        height=args.height,
        fov_v_deg=args.fov,
        frames_per_scene=args.frames_per_scene,
        objects_per_scene=tuple(args.objects_per_scene),
        distractors_per_scene=tuple(args.distractors),
        depth_noise=DEPTH_NOISE[args.depth_noise],
        color_jitter=args.color_jitter,
        mask_noise=(replace(MaskNoise.segmenter(), max_bleed_px=args.mask_bleed_px) if args.mask_noise else None),
        camera_variety=CameraVariety(per_frame=args.camera_per_frame) if args.camera_variety else None,
    )
    summary = generate(
        args.out,
        args.split,
        args.scenes,
        cfg,
        seed=args.seed,
        workers=args.workers,
        obj_ids=args.objects,
        first_scene=args.first_scene,
    )
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
