"""Package a training checkpoint for the repository: fp16 weights, the config and how it was made.

Usage:
    python -m dclpose.model.release --checkpoint runs/demo/best.pt --out checkpoints/demo --command "python -m dclpose.model.train ..."

Writes <out>/model.pt (fp16 weights + config; `dclpose.model.train.load_model_checkpoint` reads it back in
fp32) and <out>/model_card.json (config, parameter count, training step and samples, the command).
Dropping the optimiser state and halving the weights takes a 3.7 M-parameter model from ~44 MB
to ~7 MB; the fp16 rounding changes poses by far less than the parity tolerances (see tests).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from dclpose.core.artifacts import sha256_file


def release(checkpoint: Path, out: Path, command: str | None = None) -> Path:
    """Writes the fp16 release of a checkpoint into `out`; returns the model file's path."""
    ckpt = torch.load(checkpoint, map_location="cpu", weights_only=False)
    state = {k: (v.half() if v.is_floating_point() else v) for k, v in ckpt["model"].items()}
    out.mkdir(parents=True, exist_ok=True)
    path = out / "model.pt"
    tmp = path.with_suffix(".tmp")
    torch.save({"config": ckpt["config"], "model": state, "schedule": ckpt.get("schedule", {}),
                "args": ckpt.get("args", {})}, tmp)
    tmp.replace(path)
    card = {"source_checkpoint": str(checkpoint), "config": ckpt["config"],
            "parameters": int(sum(v.numel() for v in state.values() if v.is_floating_point())),
            "schedule": ckpt.get("schedule", {}), "train_args": ckpt.get("args", {}),
            "command": command, "weights": "float16", "sha256": sha256_file(path)}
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
