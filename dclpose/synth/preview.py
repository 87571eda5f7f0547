"""Draw the ground-truth poses of one BOP frame: model outline, 3D box and axes per object.

Usage:
    python -m dclpose.synth.preview --dataset data/demo --split test --scene 0 --im 0 --out docs/synth_frame.png

Works on any BOP dataset (synthetic or real YCB-V / LM-O): it reads only BOP files.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from dclpose.core.bop.models import load_model, read_models_info
from dclpose.core.bop.scene import BopScene
from dclpose.core.draw import GT_COLOR, draw_pose
from dclpose.core.imageio import write_rgb
from dclpose.core.mesh import sample_surface


def render_gt_overlay(dataset: Path, split: str, scene_id: int, im_id: int, n_points: int = 20000) -> np.ndarray:
    """Returns the frame's RGB (H, W, 3) uint8 with every ground-truth pose drawn on it."""
    scene = BopScene(Path(dataset) / split / f"{scene_id:06d}")
    infos = read_models_info(Path(dataset) / "models" / "models_info.json")
    cam = scene.camera(im_id)
    rgb = scene.rgb(im_id)
    rng = np.random.default_rng(0)
    visib = {i: g.visib_fract for i, g in enumerate(scene.gt_info(im_id))} if scene.gt_infos else {}
    for gt_idx, gt in enumerate(scene.gt(im_id)):
        if visib.get(gt_idx, 1.0) <= 0.0:
            continue
        mesh = load_model(Path(dataset) / "models", gt.obj_id)
        points, _ = sample_surface(mesh.vertices, mesh.faces, n_points, rng)
        sym = " (sym)" if infos[gt.obj_id].is_symmetric else ""
        rgb = draw_pose(
            rgb, cam.K, gt.R, gt.t_m, points, GT_COLOR, label=f"obj {gt.obj_id}{sym} visib {visib.get(gt_idx, 1.0):.2f}"
        )
    return rgb


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m dclpose.synth.preview", description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", type=Path, required=True, help="BOP dataset root")
    ap.add_argument("--split", default="test", help="split folder")
    ap.add_argument("--scene", type=int, default=0, help="scene id")
    ap.add_argument("--im", type=int, default=0, help="image id")
    ap.add_argument("--out", type=Path, required=True, help="PNG to write")
    args = ap.parse_args(argv)
    overlay = render_gt_overlay(args.dataset, args.split, args.scene, args.im)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_rgb(args.out, overlay)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
