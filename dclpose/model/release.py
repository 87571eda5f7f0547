"""Package a training checkpoint for the repository: fp16 weights, the config and how it was made.

Usage:
    python -m dclpose.model.release --checkpoint runs/demo/best.pt --out checkpoints/demo \\
        --command "python -m dclpose.model.train ..."

Writes <out>/model.pt (a ``dclpose.model.checkpoint`` without the optimiser: fp16 weights, the model
and training configs, the schedule; ``load_model_checkpoint`` reads it back in fp32) and
<out>/model_card.json (config, parameter count, training step and samples, the training config, the
command). Dropping the optimiser state and halving the weights takes a 3.7 M-parameter model from
~44 MB to ~7 MB; the fp16 rounding changes poses by far less than the parity tolerances (see tests).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dclpose.core.artifacts import sha256_file
from dclpose.model.checkpoint import load_checkpoint, save_checkpoint, train_config
from dclpose.model.config import DCLConfig


def release(checkpoint: Path, out: Path, command: str | None = None) -> Path:
    """Writes the fp16 release of a checkpoint into `out`; returns the model file's path."""
    ckpt = load_checkpoint(checkpoint)
    out.mkdir(parents=True, exist_ok=True)
    path = save_checkpoint(
        out / "model.pt",
        ckpt["model"],
        DCLConfig.from_dict(ckpt["config"]),
        train=train_config(ckpt),
        schedule=ckpt["schedule"],
        half=True,
    )
    card = {
        "source_checkpoint": str(checkpoint),
        "config": ckpt["config"],
        "parameters": int(sum(v.numel() for v in ckpt["model"].values() if v.is_floating_point())),
        "schedule": ckpt["schedule"],
        "train": ckpt["train"],
        "command": command,
        "weights": "float16",
        "sha256": sha256_file(path),
    }
    (out / "model_card.json").write_text(json.dumps(card, indent=2, default=str))
    return path


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m dclpose.model.release", description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--command", default=None, help="the training command, recorded in the model card")
    args = ap.parse_args(argv)
    print(f"wrote {release(args.checkpoint, args.out, args.command)}")


if __name__ == "__main__":
    main()
