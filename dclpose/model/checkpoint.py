"""The checkpoint format: written by ``save_checkpoint`` and read by ``load_checkpoint`` /
``load_model_checkpoint`` only (training, releases, export, evaluation and the tests go through here).

A checkpoint is one ``torch.save``'d dict of plain values and tensors (it loads with
``weights_only=True``):

- ``format``: ``FORMAT_VERSION`` (2). Checkpoints without it are format 1 (written before this
  module) and still load.
- ``config``: ``DCLConfig.to_dict()``, the frozen model config: the checkpoint rebuilds its network.
- ``model``: the network's ``state_dict`` (fp32 in training checkpoints, fp16 in releases; loaded
  back in fp32).
- ``train``: ``TrainConfig.to_dict()``, how the run was made (format 1 kept the argparse namespace
  of the run's last invocation as ``args``: ``load_checkpoint`` converts it and keeps ``args``).
- ``schedule``: where the run stood: ``step``, ``samples``, ``best`` (validation ADD(-S) < 0.1 d, %),
  ``elapsed_s`` (training wall time over every session), ``world_size`` (processes of the session
  that wrote it; absent in format 1).
- ``optimizer``: the Adam state (training checkpoints only: what makes one resumable).

Files are written atomically: a crash mid-write leaves the previous checkpoint.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from dclpose.model.config import DCLConfig, TrainConfig
from dclpose.model.network import DCLNet

FORMAT_VERSION = 2


def save_checkpoint(
    path: str | Path,
    model: torch.nn.Module | Mapping[str, torch.Tensor],
    cfg: DCLConfig,
    *,
    train: TrainConfig | None = None,
    schedule: Mapping[str, Any] | None = None,
    optimizer: torch.optim.Optimizer | Mapping[str, Any] | None = None,
    half: bool = False,
) -> Path:
    """Writes a checkpoint atomically and returns its path.

    Args:
        model: the network (a DistributedDataParallel wrapper is unwrapped) or its state_dict.
        cfg: the network's config; train: the run's (None: a checkpoint not made by a training run).
        schedule: step, samples, best, elapsed_s, world_size (module docstring); optimizer: the
            optimiser or its state_dict (None for a release).
        half: store floating-point weights in fp16 (a release: about a quarter of the bytes).
    """
    path = Path(path)
    module = getattr(model, "module", model)
    state = module.state_dict() if isinstance(module, torch.nn.Module) else dict(module)
    if half:
        state = {k: (v.half() if v.is_floating_point() else v) for k, v in state.items()}
    ckpt: dict[str, Any] = {
        "format": FORMAT_VERSION,
        "config": cfg.to_dict(),
        "model": state,
        "train": None if train is None else train.to_dict(),
        "schedule": dict(schedule or {}),
    }
    if optimizer is not None:
        ckpt["optimizer"] = optimizer.state_dict() if hasattr(optimizer, "state_dict") else dict(optimizer)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        torch.save(ckpt, tmp)
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def load_checkpoint(path: str | Path, map_location="cpu") -> dict[str, Any]:
    """Returns a checkpoint as the current format's dict (module docstring), whatever format it is in.

    ``config`` and ``train`` stay plain dicts (``DCLConfig.from_dict`` / ``train_config``);
    ``schedule`` is ``{}`` when the file has none and ``optimizer`` absent when it is not resumable.
    Raises ``ValueError`` for a file that is not a dclpose checkpoint or is of a newer format.
    """
    raw = torch.load(Path(path), map_location=map_location, weights_only=True)
    if not isinstance(raw, dict) or "config" not in raw or "model" not in raw:
        keys = sorted(raw) if isinstance(raw, dict) else type(raw).__name__
        raise ValueError(f"{path} is not a dclpose checkpoint (needs 'config' and 'model', has {keys})")
    version = int(raw.get("format", 1))
    if version > FORMAT_VERSION:
        raise ValueError(f"{path} is checkpoint format {version}; this dclpose reads up to {FORMAT_VERSION}")
    ckpt = dict(raw)
    ckpt["format"] = version
    ckpt["schedule"] = dict(raw.get("schedule") or {})
    if raw.get("train") is not None:
        ckpt["train"] = TrainConfig.from_dict(raw["train"]).to_dict()
    else:
        ckpt["train"] = None
        if "args" in raw:  # format 1; an args dict that does not convert leaves the weights loadable
            try:
                ckpt["train"] = TrainConfig.from_legacy_args(raw["args"] or {}).to_dict()
            except (TypeError, ValueError):
                pass
    return ckpt


def train_config(ckpt: Mapping[str, Any]) -> TrainConfig | None:
    """Returns the TrainConfig of a ``load_checkpoint`` dict (None: not made by a training run)."""
    return None if ckpt.get("train") is None else TrainConfig.from_dict(ckpt["train"])


def model_from_checkpoint(ckpt: Mapping[str, Any], pose_head: str | None = None) -> tuple[DCLNet, DCLConfig]:
    """Returns (network in eval mode, its config) of a ``load_checkpoint`` dict.

    ``pose_head="lsq"`` rebuilds a direct-regression network with the weighted least-squares fit
    on its own FDA correspondences and confidences (the ablation at equal weights): the direct
    head's weights are dropped, every other weight must load.
    """
    cfg = DCLConfig.from_dict(ckpt["config"])
    state = {k: (v.float() if v.is_floating_point() else v) for k, v in ckpt["model"].items()}
    if pose_head is None or pose_head == cfg.pose_head:
        net = DCLNet(cfg)
        net.load_state_dict(state)
        return net.eval(), cfg
    cfg = DCLConfig.from_dict({**cfg.to_dict(), "pose_head": pose_head})
    net = DCLNet(cfg)
    missing, _unused = net.load_state_dict(state, strict=False)
    if missing:
        raise ValueError(f"pose_head={pose_head!r} needs weights the checkpoint lacks: {missing[:5]}")
    return net.eval(), cfg


def load_model_checkpoint(
    path: str | Path, map_location="cpu", pose_head: str | None = None
) -> tuple[DCLNet, DCLConfig, dict[str, Any]]:
    """Returns (network in eval mode, its config, the ``load_checkpoint`` dict); ``pose_head`` as in
    ``model_from_checkpoint``."""
    ckpt = load_checkpoint(path, map_location)
    net, cfg = model_from_checkpoint(ckpt, pose_head)
    return net, cfg, ckpt


__all__ = [
    "FORMAT_VERSION",
    "save_checkpoint",
    "load_checkpoint",
    "load_model_checkpoint",
    "model_from_checkpoint",
    "train_config",
]
