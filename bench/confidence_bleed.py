"""Does the confidence head down-weight the points a segmenter's mask bled in?

On a split made with `--mask-noise` (mask_visib/ holds the corrupted masks the network is given,
mask_visib_gt/ the exact ones), every observed point the network sees is classed by its pixel:
on the object (inside the exact mask) or bled in (outside it: background or a neighbour). The
table prints, per object and overall, the share of bled-in points, their mean confidence s
(sigmoid of the confidence head) against the object points', and the share of the pose head's
softmax weight that lands on bled-in points (their share of the pooled feature).

Usage:
    python bench/confidence_bleed.py --checkpoint checkpoints/demo/model.pt --data data/demo \\
        --split test_masks [--max-targets 400] [--threads 2]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dclpose.core.imageio import read_mask  # noqa: E402
from dclpose.core.objects import load_object_models  # noqa: E402
from dclpose.core.preprocess import PreprocessError, normalise_model_points  # noqa: E402
from dclpose.model.checkpoint import load_model_checkpoint  # noqa: E402
from dclpose.model.crops import load_or_build_crops  # noqa: E402


def exact_mask_crop(root: Path, split: str, crop) -> np.ndarray:
    """The exact visible mask of a crop's target, cut to the crop's window."""
    path = root / split / f"{crop.scene_id:06d}" / "mask_visib_gt" / f"{crop.im_id:06d}_{crop.gt_idx:06d}.png"
    if not path.is_file():
        raise SystemExit(f"{path} does not exist: make the split with the generator's --mask-noise")
    full = read_mask(path)
    x0, y0 = crop.offset_xy
    h, w = crop.mask_visib.shape
    return full[y0 : y0 + h, x0 : x0 + w]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--split", default="test_masks")
    ap.add_argument("--max-targets", type=int, default=400, help="evenly spaced targets of the split")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    net, cfg, _ = load_model_checkpoint(args.checkpoint)
    objects = load_object_models(args.data / "models", cfg.n_model, seed=0)
    crops = load_or_build_crops(args.data, args.split, min_visib_fract=0.1, progress=False)  # model.evaluate's key
    pick = np.linspace(0, len(crops) - 1, min(args.max_targets, len(crops))).astype(int)
    rows: dict[int, list] = {}
    for i in pick:
        crop = crops[i]
        obj = objects[crop.obj_id]
        try:
            obs = crop.observe(obj.diameter_m, cfg.n_obs, seed=int(i))
        except PreprocessError:
            continue
        exact = exact_mask_crop(args.data, args.split, crop)
        bled = ~exact[obs.pixels_vu[:, 0], obs.pixels_vu[:, 1]]
        f = lambda a: torch.as_tensor(np.asarray(a, np.float32))[None]  # noqa: E731
        with torch.no_grad():
            out = net(
                f(obs.points_norm),
                f(obs.colors),
                f(normalise_model_points(obj.points_m, obj.diameter_m)),
                f(obj.colors),
            )
        s = out["conf_obs"][0].float().numpy().reshape(-1)
        logits = out["conf_obs_logit"][0].float().numpy().reshape(-1)
        w = np.exp(logits - logits.max())
        w /= w.sum()  # the observed half of the pose head's softmax, renormalised
        rows.setdefault(crop.obj_id, []).append(
            (
                bled.mean(),
                s[bled].mean() if bled.any() else np.nan,
                s[~bled].mean() if (~bled).any() else np.nan,
                w[bled].sum(),
            )
        )
    print(
        "| object | targets | bled-in points (%) | mean s, bled-in | mean s, object | softmax weight on bled-in (%) |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    everything = []
    for oid in sorted(rows):
        a = np.array(rows[oid], np.float64)
        everything.append(a)
        print(
            f"| {oid} | {len(a)} | {100 * a[:, 0].mean():.1f} | {np.nanmean(a[:, 1]):.3f} | "
            f"{np.nanmean(a[:, 2]):.3f} | {100 * a[:, 3].mean():.1f} |"
        )
    a = np.concatenate(everything)
    print(
        f"| all | {len(a)} | {100 * a[:, 0].mean():.1f} | {np.nanmean(a[:, 1]):.3f} | "
        f"{np.nanmean(a[:, 2]):.3f} | {100 * a[:, 3].mean():.1f} |"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
