"""Training throughput of a DCL-Net preset, fp32 against bf16 autocast, measured side by side.

Usage:
    python bench/train_throughput.py --preset demo --batch-size 16 --steps 15 --rounds 3

Times forward + loss + backward + Adam step on fixed random inputs (data loading excluded),
alternating fp32 and bf16 rounds so machine noise hits both alike. Prints a markdown table.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from datetime import date

import numpy as np
import torch

from dclpose.core.rotations import random_rotations
from dclpose.model.config import DCLConfig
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


def time_steps(net, opt, cfg, batch, steps: int, bf16: bool) -> float:
    """Returns seconds per step over `steps` steps (after one untimed warm-up step)."""

    def step():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = net(batch["points_obs"], batch["colors_obs"], batch["points_model"], batch["colors_model"])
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
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--steps", type=int, default=15)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=len(os.sched_getaffinity(0)))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = getattr(DCLConfig, args.preset)()
    net = DCLNet(cfg).train()
    opt = torch.optim.Adam(net.parameters(), lr=1e-4)
    batch = make_batch(cfg, args.batch_size)
    times = {False: [], True: []}
    for _ in range(args.rounds):
        for bf16 in (False, True):
            times[bf16].append(time_steps(net, opt, cfg, batch, args.steps, bf16))
    print(
        f"{args.preset} preset, batch {args.batch_size}, {args.threads} threads, torch {torch.__version__}, "
        f"{platform.processor() or platform.machine()}, {date.today()}; "
        f"median of {args.rounds} rounds x {args.steps} steps"
    )
    print("\n| precision | s / step | samples / s | speed-up |\n|---|---:|---:|---:|")
    base = np.median(times[False])
    for bf16 in (False, True):
        med = float(np.median(times[bf16]))
        print(
            f"| {'bf16 autocast' if bf16 else 'fp32'} | {med:.3f} | {args.batch_size / med:.1f} | {base / med:.2f}x |"
        )


if __name__ == "__main__":
    main()
