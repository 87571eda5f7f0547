"""Train DCL-Net on a BOP split.

Usage:
    python -m dclpose.model.train --data data/demo --preset demo --out runs/demo --max-minutes 90 --bf16
    python -m dclpose.model.train --out runs/demo --resume            # continue from runs/demo/last.pt
    torchrun --nproc-per-node 2 -m dclpose.model.train --data ... --out ...   # DDP (gloo on the CPU)

Writes into --out: config.json (the model config, the run's TrainConfig and this session's options),
log.csv (one row per logged step and per validation), curve.png (learning curve), last.pt
(resumable: model, optimiser, schedule, step) and best.pt (best validation ADD(-S) < 0.1 d). Every
checkpoint (``dclpose.model.checkpoint``) holds the frozen model config and the TrainConfig
(``dclpose.model.config``); ``--resume`` trains on with the stored TrainConfig, changed only where
the command line may change it (``TrainConfig.RESUMABLE``: schedule length, training splits,
validation cadence and size); any other option given with ``--resume`` must equal the run's.

Under DDP every rank trains on its share of each epoch with the gradients averaged, so the ranks
hold the same parameters; rank 0 alone validates, logs and writes checkpoints. A time budget
(--max-minutes) is agreed between the ranks each step (the same learning rate everywhere, and all
stop at the same step).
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

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, DistributedSampler, RandomSampler, Sampler
from tqdm import tqdm

from dclpose.core.metrics import summarize
from dclpose.core.objects import load_object_models
from dclpose.model.checkpoint import (
    FORMAT_VERSION,
    load_checkpoint,
    load_model_checkpoint,  # noqa: F401  (re-exported: older importers)
    save_checkpoint,
    train_config,
)
from dclpose.model.config import FREEZES, DCLConfig, TrainConfig
from dclpose.model.crops import load_or_build_crops
from dclpose.model.dataset import Augment, PoseDataset
from dclpose.model.losses import dcl_loss
from dclpose.model.network import DCLNet
from dclpose.model.predict import evaluate_dataset

# Set by tests/test_train_ddp.py only: each rank writes its final weights there as rank<r>.pt.
RANK_STATE_ENV = "DCLPOSE_TRAIN_RANK_STATE_DIR"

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


def fixed_budget_command(data: Path, out: Path, max_steps: int, batch_size: int, *extra: str) -> list[str]:
    """The command line of a run of exactly ``max_steps`` steps without validation, in bf16 (resumed
    where ``out`` holds a last.pt), then the ``extra`` flags: the benchmarks' equal-budget runs."""
    return [
        *(sys.executable, "-m", "dclpose.model.train", "--data", str(data), "--out", str(out)),
        *("--max-steps", str(max_steps), "--batch-size", str(batch_size), "--bf16", "--val-split", ""),
        *(["--resume"] if (out / "last.pt").exists() else []),
        *extra,
    ]


@torch.no_grad()
def encode_objects(net: DCLNet, dataset: PoseDataset, freeze: str) -> dict[int, dict[str, torch.Tensor]]:
    """Every object's ``DCLNet.frozen_features`` (one (N_Y, C) float32 tensor under ``forward``'s
    keyword), the frozen modules in eval mode (as ``dclpose export`` computes the served features)."""
    for m in net.frozen_modules(freeze):
        m.eval()
    feats = {}
    for obj_id, points_norm in dataset.model_norm.items():
        points = torch.as_tensor(np.asarray(points_norm, np.float32))[None]
        colors = torch.as_tensor(np.asarray(dataset.objects[obj_id].colors, np.float32))[None]
        feats[obj_id] = {k: v[0].float() for k, v in net.frozen_features(freeze, points, colors).items()}
    return feats


def _parser(defaults: bool = True) -> argparse.ArgumentParser:
    """The CLI; ``defaults=False`` leaves out every option not given (what a resume was asked to change)."""
    d = TrainConfig()
    ap = argparse.ArgumentParser(
        prog="python -m dclpose.model.train",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        argument_default=None if defaults else argparse.SUPPRESS,
    )

    def opt(*flags, default=None, **kw):
        ap.add_argument(*flags, **kw, **({"default": default} if defaults else {}))

    opt("--data", type=Path, help="BOP dataset root (with models/)")
    opt("--train-split", default=d.train_split, help="split folder(s), comma-separated, e.g. train,train_cam")
    opt("--val-split", default=d.val_split, help="split for validation during training ('' = none)")
    opt("--val-samples", type=int, default=d.val_samples, help="validation targets per evaluation")
    opt("--preset", choices=("tiny", "demo", "paper"), default=d.preset)
    opt("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides, e.g. grid=24 fda=p2p")
    opt("--out", type=Path, required=True, help="run folder")
    opt("--resume", action="store_true", default=False, help="continue from <out>/last.pt")
    opt("--batch-size", type=int, default=d.batch_size, help="per process")
    opt("--lr", type=float, default=d.lr, help="Adam learning rate (the official code's)")
    opt("--warmup-steps", type=int, default=d.warmup_steps, help="linear warm-up before the cosine decay")
    opt("--epochs", type=float, default=d.epochs, help="schedule length in epochs")
    opt(
        "--max-minutes",
        type=float,
        default=None,
        help="stop this session after this wall time (the schedule still spans --epochs)",
    )
    opt("--max-steps", type=int, default=d.max_steps, help="schedule length in steps (overrides --epochs)")
    opt(
        "--bf16",
        action="store_true",
        default=False,
        help="bf16 autocast (AMX / AVX512-BF16 CPUs; far slower elsewhere)",
    )
    opt(
        "--freeze",
        choices=FREEZES,
        default=d.freeze,
        help="keep part of the network as --init has it, what of the CAD side is frozen computed once per "
        "object so a step skips it: model_backbone (the model-side backbone; its FDA heads still train), "
        "backbones (both voxel backbones; the observation's runs without a backward) or model_encoder "
        "(all of encode_model: the served CAD features do not change); a fine-tune's option",
    )
    opt("--threads", type=int, default=None, help="torch intra-op threads (default: usable CPUs / processes)")
    opt("--log-every", type=int, default=20, help="steps between log rows")
    opt("--no-progress", action="store_true", default=False, help="no progress bars (building the crop caches)")
    opt("--val-every", type=int, default=d.val_every, help="steps between validations (and last.pt writes)")
    opt("--seed", type=int, default=d.seed)
    opt("--no-augment", action="store_true", default=False, help="the same as --augment none")
    opt(
        "--augment",
        choices=("realistic", "classic", "none"),
        default=d.augment,
        help="realistic: segmenter-like masks + sensor depth noise (the demo model's); "
        "classic: erosion and occlusion only (the first demo model's)",
    )
    opt(
        "--val-masks",
        choices=("exact", "segmenter"),
        default=d.val_masks,
        help="validation masks: exact, or corrupted like a segmenter's (what best.pt is chosen on)",
    )
    opt("--init", type=Path, default=None, help="start from this checkpoint's weights (not its schedule)")
    return ap


# not part of a run's TrainConfig
SESSION_OPTIONS = ("out", "resume", "threads", "log_every", "max_minutes", "no_progress")


def train_fields(options: dict) -> dict:
    """Returns the TrainConfig fields of parsed CLI options (``vars`` of a namespace, or part of one)."""
    out = {k: v for k, v in options.items() if k not in SESSION_OPTIONS + ("set", "no_augment")}
    if "set" in options:
        out["overrides"] = tuple(options["set"] or ())
    if options.get("no_augment"):
        out["augment"] = "none"
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in out.items()}


def main(argv: list[str] | None = None) -> None:
    args = _parser().parse_args(argv)

    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if world > 1:
        dist.init_process_group("gloo")
    is_main = rank == 0
    bars = is_main and not args.no_progress
    torch.set_num_threads(args.threads or max(1, len(os.sched_getaffinity(0)) // world))
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    ckpt = None
    if args.resume:
        if not (out / "last.pt").is_file():
            raise SystemExit(f"--resume: no {out / 'last.pt'}")
        ckpt = load_checkpoint(out / "last.pt")
        if "optimizer" not in ckpt:
            raise SystemExit(f"--resume: {out / 'last.pt'} has no optimiser state (a release?)")
        stored = train_config(ckpt)
        try:
            if stored is None:  # a checkpoint not written by a training run: the command line's options
                train = TrainConfig.from_dict(train_fields(vars(args)))
            else:
                train = stored.resume_with(train_fields(vars(_parser(defaults=False).parse_args(argv))))
        except ValueError as err:
            raise SystemExit(f"--resume: {err}") from None
        cfg = DCLConfig.from_dict(ckpt["config"])
    else:
        if args.data is None:
            raise SystemExit("--data is required unless --resume")
        try:
            train = TrainConfig.from_dict(train_fields(vars(args)))
        except ValueError as err:
            raise SystemExit(str(err)) from None
        cfg = build_config(train.preset, parse_overrides(list(train.overrides)))
    if train.data is None:
        raise SystemExit(f"the run records no dataset: pass --data (resuming {out / 'last.pt'})")
    data = Path(train.data)
    torch.manual_seed(train.seed + rank)

    objects = load_object_models(data / "models", cfg.n_model, seed=0)
    if world > 1 and not is_main:
        dist.barrier()  # rank 0 builds missing crop caches first, the others read them
    train_crops = [
        c
        for split in train.train_split.split(",")
        if split.strip()
        for c in load_or_build_crops(data, split.strip(), progress=bars)
    ]
    augment = {"none": None, "classic": Augment(), "realistic": Augment.realistic()}[train.augment]
    train_set = PoseDataset(train_crops, objects, cfg.n_obs, augment, seed=train.seed)
    val_set = None
    if train.val_split and (data / train.val_split).is_dir():
        val_set = PoseDataset(
            load_or_build_crops(data, train.val_split, progress=bars),
            objects,
            cfg.n_obs,
            Augment.masks_only() if train.val_masks == "segmenter" else None,
            seed=123,
        )
    if world > 1 and is_main:
        dist.barrier()

    net = DCLNet(cfg)
    if train.init is not None and ckpt is None:
        net.load_state_dict(
            {k: (v.float() if v.is_floating_point() else v) for k, v in load_checkpoint(train.init)["model"].items()}
        )
    if ckpt is not None:
        net.load_state_dict(ckpt["model"])
    if train.freeze != "none" and train.init is None:
        raise SystemExit(f"--freeze {train.freeze} keeps the weights of --init: give --init")
    frozen = net.frozen_modules(train.freeze)
    for m in frozen:
        m.requires_grad_(False)
    # DDP broadcasts rank 0's parameters and buffers here, so every rank starts from the same weights.
    model = torch.nn.parallel.DistributedDataParallel(net) if world > 1 else net
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=train.lr)
    # The frozen part's output per object is fixed (the dataset's model points are the same for every
    # sample of an object): computed once, in eval mode, as the export computes the served features.
    cached = encode_objects(net, train_set, train.freeze) if frozen else None

    def train_mode() -> None:
        model.train()
        for m in frozen:
            m.eval()

    # Batches per rank and epoch: DistributedSampler pads the epoch to a multiple of the world size.
    per_rank = math.ceil(len(train_set) / world)
    steps_per_epoch = per_rank // train.batch_size
    if steps_per_epoch < 1:
        raise SystemExit(
            f"{len(train_set)} training targets over {world} process(es) fill no batch of {train.batch_size}"
        )
    total_steps = train.max_steps if train.max_steps is not None else int(train.epochs * steps_per_epoch)
    step, samples, best, elapsed_before = 0, 0, -1.0, 0.0
    if ckpt is not None:
        opt.load_state_dict(ckpt["optimizer"])
        sched = ckpt["schedule"]
        step, samples, best = sched["step"], sched["samples"], sched["best"]
        elapsed_before = sched["elapsed_s"]
    if is_main:
        session = {
            "out": str(out),
            "resume": args.resume,
            "threads": args.threads,
            "log_every": args.log_every,
            "max_minutes": args.max_minutes,
            "world_size": world,
            "started_at_step": step,
        }
        (out / "config.json").write_text(
            json.dumps(
                {"format": FORMAT_VERSION, "model": cfg.to_dict(), "train": train.to_dict(), "session": session},
                indent=2,
            )
        )
        print(
            f"{sum(p.numel() for p in net.parameters()) / 1e6:.2f} M parameters, {len(train_set)} training targets, "
            f"{world} process(es), {steps_per_epoch} steps/epoch, {total_steps} steps scheduled, "
            f"starting at step {step}"
        )
        from dclpose.runtime.sessions import cpu_has_native_bf16

        if train.bf16 and not cpu_has_native_bf16():
            print(
                "warning: --bf16 on a CPU without AMX-BF16 or AVX512-BF16: torch emulates bf16 here, "
                "~35x slower than fp32 (51 against 1.4 s a step of 16 on an AVX2-only AMD EPYC); drop --bf16"
            )

    log_path = out / "log.csv"
    fields = [
        "kind",
        "step",
        "epoch",
        "samples",
        "elapsed_s",
        "lr",
        "samples_per_s",
        *LOSS_KEYS,
        "val_auc",
        "val_adds_2cm",
        "val_add_01d",
        "val_re_median_deg",
        "val_te_mean_mm",
    ]
    new_log = not log_path.exists() or ckpt is None
    log_file = open(log_path, "w" if new_log else "a", newline="") if is_main else None
    writer = csv.DictWriter(log_file, fieldnames=fields) if log_file is not None else None
    if writer is not None and new_log:
        writer.writeheader()

    def log_row(row: dict) -> None:
        """Appends a row to log.csv (only the main process logs)."""
        assert writer is not None and log_file is not None
        writer.writerow(row)
        log_file.flush()

    def schedule_state() -> dict:
        return {
            "step": step,
            "samples": samples,
            "best": best,
            "world_size": world,
            "elapsed_s": elapsed_before + time.perf_counter() - t_start,
        }

    def checkpoint(name: str) -> None:
        save_checkpoint(out / name, model, cfg, train=train, schedule=schedule_state(), optimizer=opt)

    def validate() -> None:
        nonlocal best
        records, _ = evaluate_dataset(net, val_set, objects, max_samples=train.val_samples, autocast_bf16=train.bf16)
        train_mode()
        mean = summarize(records).mean
        row = {
            "kind": "val",
            "step": step,
            "epoch": round(step / steps_per_epoch, 3),
            "samples": samples,
            "elapsed_s": round(elapsed_before + time.perf_counter() - t_start, 1),
            "val_auc": round(mean["adds_auc"], 2),
            "val_adds_2cm": round(mean["adds_lt_2cm"], 2),
            "val_add_01d": round(mean["add_s_lt_0_1d"], 2),
            "val_re_median_deg": round(mean["re_median_deg"], 2),
            "val_te_mean_mm": round(mean["te_mean_mm"], 2),
        }
        log_row(row)
        tqdm.write(
            f"step {step}: val ADD(-S)<0.1d {row['val_add_01d']}%  AUC {row['val_auc']}  "
            f"RE median {row['val_re_median_deg']} deg  TE {row['val_te_mean_mm']} mm"
        )
        if row["val_add_01d"] > best:
            best = row["val_add_01d"]
            checkpoint("best.pt")
        plot_curve(log_path, out / "curve.png")

    t_start = time.perf_counter()
    deadline = None if args.max_minutes is None else t_start + 60 * args.max_minutes

    def time_fraction() -> float:
        """The share of the time budget used; under DDP the ranks' largest, so that every rank sets
        the same learning rate and stops at the same step (a rank left alone in a collective hangs)."""
        if deadline is None:
            return 0.0
        f = (time.perf_counter() - t_start) / (deadline - t_start)
        if world > 1:
            agreed = torch.tensor([f], dtype=torch.float64)
            dist.all_reduce(agreed, op=dist.ReduceOp.MAX)
            f = float(agreed)
        return f

    train_mode()
    bar = tqdm(total=total_steps, initial=step, unit="step", disable=not bars, smoothing=0.05)
    acc = {k: 0.0 for k in LOSS_KEYS}
    n_acc, t_log = 0, time.perf_counter()
    used = time_fraction()
    stop = used > 1.0
    while step < total_steps and not stop:
        epoch = step // steps_per_epoch
        train_set.set_epoch(epoch)
        sampler: Sampler[int]
        if world > 1:
            sampler = DistributedSampler(train_set, world, rank, shuffle=True, seed=train.seed)
            sampler.set_epoch(epoch)
        else:
            sampler = RandomSampler(train_set, generator=torch.Generator().manual_seed(train.seed + epoch))
        loader = DataLoader(train_set, batch_size=train.batch_size, sampler=sampler, drop_last=True)
        for batch in loader:
            lr = lr_at(step, total_steps, train.lr, warmup=train.warmup_steps, time_fraction=used)
            for group in opt.param_groups:
                group["lr"] = lr
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=train.bf16):
                ids = [int(i) for i in batch["obj_id"]]
                kw = {} if cached is None else {k: torch.stack([cached[i][k] for i in ids]) for k in cached[ids[0]]}
                out_net = model(
                    batch["points_obs"], batch["colors_obs"], batch["points_model"], batch["colors_model"], **kw
                )
            out_net = {
                k: (v.float() if torch.is_tensor(v) and v.is_floating_point() else v) for k, v in out_net.items()
            }
            terms = dcl_loss(
                out_net,
                batch["points_obs"],
                batch["points_model"],
                batch["R_gt"],
                batch["t_gt_norm"],
                cfg,
                sym_continuous=batch["sym_continuous"],
                R_sym=batch["R_sym"],
                t_sym_norm=batch["t_sym_norm"],
                scale_m=batch["scale_m"].float(),
            )
            if not torch.isfinite(terms["loss"]):
                raise FloatingPointError(f"non-finite loss at step {step}: { {k: float(v) for k, v in terms.items()} }")
            opt.zero_grad(set_to_none=True)
            terms["loss"].backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            opt.step()
            step += 1
            samples += train.batch_size * world
            for k in LOSS_KEYS:
                acc[k] += float(terms[k].detach())
            n_acc += 1
            bar.update(1)
            if is_main and step % args.log_every == 0:
                now = time.perf_counter()
                row = {
                    "kind": "train",
                    "step": step,
                    "epoch": round(step / steps_per_epoch, 3),
                    "samples": samples,
                    "elapsed_s": round(elapsed_before + now - t_start, 1),
                    "lr": f"{lr:.2e}",
                    "samples_per_s": round(n_acc * train.batch_size * world / (now - t_log), 2),
                    **{k: f"{acc[k] / n_acc:.5f}" for k in LOSS_KEYS},
                }
                log_row(row)
                bar.set_postfix(
                    loss=f"{acc['loss'] / n_acc:.4f}",
                    pose_mm=f"{1000 * acc['final_pose_m'] / n_acc:.1f}",
                    sps=row["samples_per_s"],
                )
                if not bars and step % (args.log_every * max(1, total_steps // (20 * args.log_every))) == 0:
                    print(  # without bars, a plain line about every 5 % of the schedule
                        f"step {step}/{total_steps}: loss {acc['loss'] / n_acc:.4f}, "
                        f"{row['samples_per_s']} samples/s, {(elapsed_before + now - t_start) / 60:.1f} min",
                        flush=True,
                    )
                acc = {k: 0.0 for k in LOSS_KEYS}
                n_acc, t_log = 0, now
            if is_main and step % train.val_every == 0:
                if val_set is not None:
                    validate()
                checkpoint("last.pt")
            used = time_fraction()
            if step >= total_steps or used > 1.0:
                stop = True
                break
    bar.close()
    if os.environ.get(RANK_STATE_ENV):
        dump = Path(os.environ[RANK_STATE_ENV])
        dump.mkdir(parents=True, exist_ok=True)
        save_checkpoint(dump / f"rank{rank}.pt", model, cfg, train=train, schedule={**schedule_state(), "rank": rank})
    if is_main:
        if val_set is not None and step % train.val_every != 0:
            validate()
        checkpoint("last.pt")
        plot_curve(log_path, out / "curve.png")
        print(f"stopped at step {step} ({samples} samples, {(time.perf_counter() - t_start) / 60:.1f} min this run)")
    if world > 1:
        dist.destroy_process_group()


if __name__ == "__main__":
    main()
