"""Training throughput of a DCL-Net preset, fp32 against bf16 autocast, measured side by side.

Usage:
    python bench/train_throughput.py --preset demo --batch-size 16 --steps 15 --rounds 3
    python bench/train_throughput.py --batch-size 8 16 --precisions fp32 --steps 6 --rounds 3
    python bench/train_throughput.py --batch-size 16 --precisions fp32 --freeze none model_backbone model_encoder
    python bench/train_throughput.py --batch-size 16 --precisions fp32 --freeze none model_backbone backbones \
        --refine-iters 2 1

Times forward + loss + backward + Adam step on fixed random inputs (data loading excluded),
alternating every (batch size, precision, freeze, iterations) within each round so machine noise hits all alike.
``--freeze`` times the fine-tune option of that name: the frozen part of the CAD side (its model
backbone, or all of ``encode_model``) run once before the clock starts, as training caches it;
``--refine-iters`` the model's DCL-Net refinement iterations (``dclpose train --set refine_iters=K``).
Prints a markdown table; samples / s is what a time-budgeted fine-tune turns into progress.
"""

from __future__ import annotations

import argparse
import os
import time
from datetime import date

import numpy as np
import torch

from dclpose.core.rotations import random_rotations
from dclpose.model.config import FREEZES, DCLConfig
from dclpose.model.losses import dcl_loss
from dclpose.model.network import DCLNet


def make_batch(cfg: DCLConfig, B: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    f = lambda a: torch.as_tensor(np.asarray(a, np.float32))  # noqa: E731
    model = rng.uniform(-0.4, 0.4, size=(B, cfg.n_model, 3))
    R = random_rotations(B, rng)
    obs = np.einsum("bij,bnj->bni", R, model[:, : cfg.n_obs]) + rng.normal(scale=0.01, size=(B, cfg.n_obs, 3))
    return {
        "points_obs": f(obs),
        "colors_obs": f(rng.random((B, cfg.n_obs, 3))),
        "points_model": f(model),
        "colors_model": f(rng.random((B, cfg.n_model, 3))),
        "R_gt": f(R),
        "t_gt_norm": f(np.zeros((B, 3))),
    }


def time_steps(
    net, opt, cfg, batch, steps: int, bf16: bool, freeze: str = "none", refine_iters: int | None = None
) -> float:
    """Returns seconds per step over `steps` steps (after one untimed warm-up step); ``freeze`` as
    ``dclpose train --freeze``: that part frozen, its output computed before the clock starts;
    ``refine_iters`` the network's refinement iterations (None: the preset's)."""
    net.refine_iters = cfg.refine_iters if refine_iters is None else refine_iters
    net.requires_grad_(True).train()  # whatever the previous case froze
    for m in net.frozen_modules(freeze):
        m.requires_grad_(False)
        m.eval()
    with torch.no_grad():
        kw = net.frozen_features(freeze, batch["points_model"], batch["colors_model"])

    def step():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = net(batch["points_obs"], batch["colors_obs"], batch["points_model"], batch["colors_model"], **kw)
        out = {k: (v.float() if torch.is_tensor(v) and v.is_floating_point() else v) for k, v in out.items()}
        loss = dcl_loss(out, batch["points_obs"], batch["points_model"], batch["R_gt"], batch["t_gt_norm"], cfg)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    step()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    return (time.perf_counter() - t0) / steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", choices=("tiny", "demo", "paper"), default="demo")
    ap.add_argument("--batch-size", type=int, nargs="+", default=[16], help="one or more batch sizes")
    ap.add_argument("--precisions", nargs="+", choices=("fp32", "bf16"), default=["fp32", "bf16"])
    ap.add_argument("--freeze", nargs="+", choices=FREEZES, default=["none"])
    ap.add_argument("--refine-iters", type=int, nargs="+", default=[None], help="(default: the preset's)")
    ap.add_argument("--steps", type=int, default=15)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=len(os.sched_getaffinity(0)))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from dclpose.runtime.sessions import cpu_summary

    cfg = getattr(DCLConfig, args.preset)()
    net = DCLNet(cfg).train()
    opt = torch.optim.Adam(net.parameters(), lr=1e-4)
    batches = {b: make_batch(cfg, b) for b in args.batch_size}
    cases = [
        (b, p, e, k) for b in args.batch_size for p in args.precisions for e in args.freeze for k in args.refine_iters
    ]
    times: dict[tuple[int, str, str, int | None], list[float]] = {c: [] for c in cases}
    for _ in range(args.rounds):
        for b, p, e, k in cases:
            times[(b, p, e, k)].append(time_steps(net, opt, cfg, batches[b], args.steps, p == "bf16", e, k))
    print(
        f"{args.preset} preset, {args.threads} threads, torch {torch.__version__}, {cpu_summary()}, "
        f"{date.today()}; median of {args.rounds} rounds x {args.steps} steps"
    )
    print(
        "\n| batch | precision | frozen | refinement iterations | s / step | samples / s | speed-up |"
        "\n|---:|---|---|---:|---:|---:|---:|"
    )
    base = args.batch_size[0] / float(np.median(times[cases[0]]))
    for b, p, e, k in cases:
        med = float(np.median(times[(b, p, e, k)]))
        label = "bf16 autocast" if p == "bf16" else "fp32"
        iters = cfg.refine_iters if k is None else k
        print(f"| {b} | {label} | {e} | {iters} | {med:.3f} | {b / med:.1f} | {b / med / base:.2f}x |")


if __name__ == "__main__":
    main()
