"""Train DCL-Net on a BOP split.

Usage:
    python -m dclpose.model.train --data data/demo --preset demo --out runs/demo --max-minutes 90 --bf16
    python -m dclpose.model.train --out runs/demo --resume            # continue from runs/demo/last.pt
    torchrun --nproc-per-node 2 -m dclpose.model.train --data ... --out ...   # DDP (gloo on the CPU)

Writes into --out: config.json, log.csv (one row per logged step and per validation),
curve.png (learning curve), last.pt (resumable: model, optimiser, schedule, step) and best.pt
(best validation ADD(-S) < 0.1 d). Every checkpoint holds the frozen model config.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import time
from pathlib import Path

import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, DistributedSampler, RandomSampler
from tqdm import tqdm

from dclpose.model.config import DCLConfig
from dclpose.model.crops import load_or_build_crops
from dclpose.model.dataset import Augment, PoseDataset
from dclpose.model.losses import dcl_loss
from dclpose.model.network import DCLNet
from dclpose.model.predict import evaluate_dataset
from dclpose.core.metrics import summarize
from dclpose.core.objects import load_object_models

LOSS_KEYS = ("loss", "p2p", "c2c", "pose", "conf", "refine", "pose_m", "final_pose_m")


def parse_overrides(items: list[str]) -> dict:
    """Returns {key: value} from KEY=VALUE strings, values parsed as JSON where possible."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set expects KEY=VALUE, got {item!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def build_config(preset: str, overrides: dict) -> DCLConfig:
    factory = {"tiny": DCLConfig.tiny, "demo": DCLConfig.demo, "paper": DCLConfig.paper}[preset]
    return DCLConfig.from_dict({**factory().to_dict(), **overrides})


def save_checkpoint(path: Path, net, opt, sched_state: dict, cfg: DCLConfig, extra: dict) -> None:
    """Writes a checkpoint atomically (a crash mid-write leaves the previous one)."""
    module = net.module if hasattr(net, "module") else net
    tmp = path.with_suffix(".tmp")
    torch.save({"config": cfg.to_dict(), "model": module.state_dict(), "optimizer": opt.state_dict(),
                "schedule": sched_state, **extra}, tmp)
    tmp.replace(path)


def load_model_checkpoint(path: Path, map_location="cpu", pose_head: str | None = None
                          ) -> tuple[DCLNet, DCLConfig, dict]:
    """Returns (network in eval mode, its config, the raw checkpoint).

    ``pose_head="lsq"`` rebuilds a direct-regression network with the weighted least-squares fit
    on its own FDA correspondences and confidences (the ablation at equal weights): the direct
    head's weights are dropped, every other weight must load.
    """
    ckpt = torch.load(path, map_location=map_location, weights_only=False)
    cfg = DCLConfig.from_dict(ckpt["config"])
    state = {k: v.float() for k, v in ckpt["model"].items()}
    if pose_head is None or pose_head == cfg.pose_head:
        net = DCLNet(cfg)
        net.load_state_dict(state)
        return net.eval(), cfg, ckpt
    cfg = DCLConfig.from_dict({**cfg.to_dict(), "pose_head": pose_head})
    net = DCLNet(cfg)
    missing, _unused = net.load_state_dict(state, strict=False)
    if missing:
        raise ValueError(f"pose_head={pose_head!r} needs weights the checkpoint lacks: {missing[:5]}")
    return net.eval(), cfg, ckpt


def lr_at(step: int, total: int, base_lr: float, warmup: int = 200, time_fraction: float = 0.0) -> float:
    """Linear warm-up then cosine decay to 5 % of the base rate.

    Progress is the larger of the step fraction and time_fraction (the share of a --max-minutes
    budget used), so a time-limited run on a busy machine still ends its schedule annealed.
    """
    if step < warmup:
        return base_lr * (step + 1) / warmup
    progress = min(1.0, max(time_fraction, (step - warmup) / max(1, total - warmup)))
    return base_lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * progress)))


def plot_curve(log_path: Path, png_path: Path) -> None:
    """Draws train loss / pose error and validation ADD(-S) against samples seen."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(open(log_path)))
    tr = [r for r in rows if r["kind"] == "train"]
    va = [r for r in rows if r["kind"] == "val"]
    fig, ax = plt.subplots(1, 3, figsize=(14, 4))
    x = [int(r["samples"]) for r in tr]
    ax[0].plot(x, [float(r["loss"]) for r in tr], lw=0.8)
    ax[0].set(title="training loss (normalised units)", xlabel="samples", yscale="log")
    ax[1].plot(x, [1000 * float(r["pose_m"]) for r in tr], lw=0.8, label="head")
    ax[1].plot(x, [1000 * float(r["final_pose_m"]) for r in tr], lw=0.8, label="refined")
    ax[1].set(title="training pose distance (mm)", xlabel="samples", yscale="log")
    ax[1].legend()
    if va:
        xv = [int(r["samples"]) for r in va]
        ax[2].plot(xv, [float(r["val_add_01d"]) for r in va], "o-", label="ADD(-S) < 0.1 d (%)")
        ax[2].plot(xv, [float(r["val_auc"]) for r in va], "s-", label="ADD-S AUC")
        ax[2].set(title="validation", xlabel="samples", ylim=(0, 100))
        ax[2].legend()
    fig.tight_layout()
    fig.savefig(png_path, dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m dclpose.model.train", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--data", type=Path, help="BOP dataset root (with models/)")
    ap.add_argument("--train-split", default="train", help="split folder(s), comma-separated, e.g. train,train_cam")
    ap.add_argument("--val-split", default="val", help="split for validation during training ('' = none)")
    ap.add_argument("--val-samples", type=int, default=400, help="validation targets per evaluation")
    ap.add_argument("--preset", choices=("tiny", "demo", "paper"), default="demo")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides, e.g. grid=24 fda=p2p")
    ap.add_argument("--out", type=Path, required=True, help="run folder")
    ap.add_argument("--resume", action="store_true", help="continue from <out>/last.pt")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (the official code's)")
    ap.add_argument("--epochs", type=float, default=50.0, help="schedule length in epochs")
    ap.add_argument("--max-minutes", type=float, default=None, help="stop after this wall time (the schedule still spans --epochs)")
    ap.add_argument("--max-steps", type=int, default=None, help="schedule length in steps (overrides --epochs)")
    ap.add_argument("--bf16", action="store_true", help="bfloat16 autocast (AMX on these CPUs)")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: all usable CPUs)")
    ap.add_argument("--log-every", type=int, default=20, help="steps between log rows")
    ap.add_argument("--val-every", type=int, default=1000, help="steps between validations")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-augment", action="store_true")
    ap.add_argument("--augment", choices=("realistic", "classic"), default="realistic",
                    help="realistic: segmenter-like masks + sensor depth noise (the demo model's); "
                         "classic: erosion and occlusion only (the first demo model's)")
    ap.add_argument("--val-masks", choices=("exact", "segmenter"), default="segmenter",
                    help="validation masks: exact, or corrupted like a segmenter's (what best.pt is chosen on)")
    ap.add_argument("--init", type=Path, default=None, help="start from this checkpoint's weights (not its schedule)")
    args = ap.parse_args(argv)

    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if world > 1:
        dist.init_process_group("gloo")
    torch.set_num_threads(args.threads or max(1, len(os.sched_getaffinity(0)) // world))
    torch.manual_seed(args.seed + rank)
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    ckpt = None
    if args.resume:
        ckpt = torch.load(out / "last.pt", map_location="cpu", weights_only=False)
        run_args = ckpt["args"]
        cfg = DCLConfig.from_dict(ckpt["config"])
        given = set(sys.argv[1:] if argv is None else argv)
        keep = ("data", "train_split", "val_split", "batch_size", "lr", "seed", "no_augment", "augment",
                "val_masks", "bf16")
        if not given & {"--epochs", "--max-steps"}:  # a resumed run may extend its schedule
            keep += ("epochs", "max_steps")
        if "--train-split" in given:  # ... or add training data (e.g. a new train_cam split)
            keep = tuple(k for k in keep if k != "train_split")
        for k in keep:
            if k in run_args:  # runs started before an option existed keep its old default
                setattr(args, k, Path(run_args[k]) if k == "data" else run_args[k])
            elif k == "augment":
                args.augment = "classic"
            elif k == "val_masks":
                args.val_masks = "exact"
    else:
        if args.data is None:
            raise SystemExit("--data is required unless --resume")
        cfg = build_config(args.preset, parse_overrides(args.set))
    is_main = rank == 0

    objects = load_object_models(args.data / "models", cfg.n_model, seed=0)
    train_crops = [c for split in str(args.train_split).split(",") if split
                   for c in load_or_build_crops(args.data, split.strip(), progress=is_main)]
    augment = None if args.no_augment else (Augment.realistic() if args.augment == "realistic" else Augment())
    train_set = PoseDataset(train_crops, objects, cfg.n_obs, augment, seed=args.seed)
    val_set = None
    if args.val_split and (args.data / args.val_split).is_dir():
        val_set = PoseDataset(load_or_build_crops(args.data, args.val_split, progress=is_main), objects, cfg.n_obs,
                              Augment.masks_only() if args.val_masks == "segmenter" else None, seed=123)

    net = DCLNet(cfg)
    if args.init is not None and ckpt is None:
        net.load_state_dict(torch.load(args.init, map_location="cpu", weights_only=False)["model"])
    model = torch.nn.parallel.DistributedDataParallel(net) if world > 1 else net
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    steps_per_epoch = max(1, len(train_set) // (args.batch_size * world))
    total_steps = args.max_steps or int(args.epochs * steps_per_epoch)
    step, samples, best, elapsed_before = 0, 0, -1.0, 0.0
    if ckpt is not None:
        net.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        step, samples, best = ckpt["schedule"]["step"], ckpt["schedule"]["samples"], ckpt["schedule"]["best"]
        elapsed_before = ckpt["schedule"]["elapsed_s"]
    if is_main:
        (out / "config.json").write_text(json.dumps({"model": cfg.to_dict(), "args": {k: str(v) for k, v in vars(args).items()}}, indent=2))
        print(f"{sum(p.numel() for p in net.parameters()) / 1e6:.2f} M parameters, {len(train_set)} training targets, "
              f"{steps_per_epoch} steps/epoch, {total_steps} steps scheduled, starting at step {step}")

    log_path = out / "log.csv"
    fields = ["kind", "step", "epoch", "samples", "elapsed_s", "lr", "samples_per_s", *LOSS_KEYS,
              "val_auc", "val_adds_2cm", "val_add_01d", "val_re_median_deg", "val_te_mean_mm"]
    new_log = not log_path.exists() or ckpt is None
    log_file = open(log_path, "w" if new_log else "a", newline="") if is_main else None
    writer = csv.DictWriter(log_file, fieldnames=fields) if is_main else None
    if is_main and new_log:
        writer.writeheader()

    def checkpoint(name: str) -> None:
        save_checkpoint(out / name, model, opt, {"step": step, "samples": samples, "best": best,
                                                  "elapsed_s": elapsed_before + time.perf_counter() - t_start},
                        cfg, {"args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}})

    def validate() -> None:
        nonlocal best
        records, _ = evaluate_dataset(net, val_set, objects, max_samples=args.val_samples, autocast_bf16=args.bf16)
        net.train()
        mean = summarize(records).mean
        row = {"kind": "val", "step": step, "epoch": round(step / steps_per_epoch, 3), "samples": samples,
               "elapsed_s": round(elapsed_before + time.perf_counter() - t_start, 1),
               "val_auc": round(mean["adds_auc"], 2), "val_adds_2cm": round(mean["adds_lt_2cm"], 2),
               "val_add_01d": round(mean["add_s_lt_0_1d"], 2),
               "val_re_median_deg": round(mean["re_median_deg"], 2), "val_te_mean_mm": round(mean["te_mean_mm"], 2)}
        writer.writerow(row)
        log_file.flush()
        tqdm.write(f"step {step}: val ADD(-S)<0.1d {row['val_add_01d']}%  AUC {row['val_auc']}  "
                   f"RE median {row['val_re_median_deg']} deg  TE {row['val_te_mean_mm']} mm")
        if row["val_add_01d"] > best:
            best = row["val_add_01d"]
            checkpoint("best.pt")
        plot_curve(log_path, out / "curve.png")

    t_start = time.perf_counter()
    deadline = None if args.max_minutes is None else t_start + 60 * args.max_minutes
    model.train()
    bar = tqdm(total=total_steps, initial=step, unit="step", disable=not is_main, smoothing=0.05)
    acc = {k: 0.0 for k in LOSS_KEYS}
    n_acc, t_log = 0, time.perf_counter()
    stop = False
    while step < total_steps and not stop:
        epoch = step // steps_per_epoch
        train_set.set_epoch(epoch)
        if world > 1:
            sampler = DistributedSampler(train_set, world, rank, shuffle=True, seed=args.seed)
            sampler.set_epoch(epoch)
        else:
            sampler = RandomSampler(train_set, generator=torch.Generator().manual_seed(args.seed + epoch))
        loader = DataLoader(train_set, batch_size=args.batch_size, sampler=sampler, drop_last=True)
        for batch in loader:
            time_fraction = 0.0 if deadline is None else (time.perf_counter() - t_start) / (deadline - t_start)
            lr = lr_at(step, total_steps, args.lr, time_fraction=time_fraction)
            for group in opt.param_groups:
                group["lr"] = lr
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.bf16):
                out_net = model(batch["points_obs"], batch["colors_obs"], batch["points_model"], batch["colors_model"])
            out_net = {k: (v.float() if torch.is_tensor(v) and v.is_floating_point() else v) for k, v in out_net.items()}
            terms = dcl_loss(out_net, batch["points_obs"], batch["points_model"], batch["R_gt"], batch["t_gt_norm"], cfg,
                             sym_continuous=batch["sym_continuous"], R_sym=batch["R_sym"],
                             t_sym_norm=batch["t_sym_norm"], scale_m=batch["scale_m"].float())
            if not torch.isfinite(terms["loss"]):
                raise FloatingPointError(f"non-finite loss at step {step}: { {k: float(v) for k, v in terms.items()} }")
            opt.zero_grad(set_to_none=True)
            terms["loss"].backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            opt.step()
            step += 1
            samples += args.batch_size * world
            for k in LOSS_KEYS:
                acc[k] += float(terms[k].detach())
            n_acc += 1
            bar.update(1)
            if is_main and step % args.log_every == 0:
                now = time.perf_counter()
                row = {"kind": "train", "step": step, "epoch": round(step / steps_per_epoch, 3), "samples": samples,
                       "elapsed_s": round(elapsed_before + now - t_start, 1), "lr": f"{lr:.2e}",
                       "samples_per_s": round(n_acc * args.batch_size * world / (now - t_log), 2),
                       **{k: f"{acc[k] / n_acc:.5f}" for k in LOSS_KEYS}}
                writer.writerow(row)
                log_file.flush()
                bar.set_postfix(loss=f"{acc['loss'] / n_acc:.4f}", pose_mm=f"{1000 * acc['final_pose_m'] / n_acc:.1f}",
                                sps=row["samples_per_s"])
                acc = {k: 0.0 for k in LOSS_KEYS}
                n_acc, t_log = 0, now
            if is_main and step % args.val_every == 0:
                if val_set is not None:
                    validate()
                checkpoint("last.pt")
            if step >= total_steps or (deadline is not None and time.perf_counter() > deadline):
                stop = True
                break
    bar.close()
    if is_main:
        if val_set is not None and step % args.val_every != 0:
            validate()
        checkpoint("last.pt")
        plot_curve(log_path, out / "curve.png")
        print(f"stopped at step {step} ({samples} samples, {(time.perf_counter() - t_start) / 60:.1f} min this run)")
    if world > 1:
        dist.destroy_process_group()


if __name__ == "__main__":
    main()
