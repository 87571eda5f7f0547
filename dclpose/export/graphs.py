"""The two ONNX graphs of a DCLNet: the object encoder and the pose graph (refinement inside).

Exporter and opset (chosen by a quick check on the tiny and demo configs, see export/README.md):
``torch.onnx.export(dynamo=True)`` at opset 18. Both exporters (legacy TorchScript at 17 / 20,
dynamo at 18 / 20) pass ``onnx.checker.check_model(full_check=True)`` and match torch to ~1e-7,
but the legacy exporter is deprecated in torch 2.13, drops the unused ``points_model`` input from
the pose graph and emits about 2.3x the nodes (shape arithmetic for the dynamic batch), while the
dynamo graph keeps the full signature. Opset 18 is the dynamo exporter's native floor in torch
2.13 (lower opsets go through the ONNX version converter); the network needs >= 16 for
ScatterElements(reduction="add") and nothing from 20 (no GridSample: the backbone gathers its 8
corners explicitly); 18 runs on onnxruntime >= 1.14. The dynamo graphs at 18 and 20 were identical
in node count. Dynamic batch with dynamo needs an example batch >= 2.

BatchNorm is folded into the preceding Linear / Conv3d in a copy of the network before export
(``fold_batchnorm``); the parity check compares the exported graph with the *unfolded* network.

Graph contract (float32; B dynamic; N_X, N_Y, C fixed):
    object_encoder.onnx  points_model (B, N_Y, 3), colors_model (B, N_Y, 3) -> model_features (B, N_Y, C)
    pose.onnx            points_obs (B, N_X, 3), colors_obs (B, N_X, 3), model_features (B, N_Y, C),
                         points_model (B, N_Y, 3) -> R (B, 3, 3), t_norm (B, 3), conf_obs (B, N_X),
                         pose_confidence (B,)
"""

from __future__ import annotations

import copy
import logging
import warnings
from pathlib import Path

import onnx
import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval, fuse_linear_bn_eval

from dclpose.model.network import DCLNet

DEFAULT_OPSET = 18
ENCODER_INPUTS = ("points_model", "colors_model")
ENCODER_OUTPUTS = ("model_features",)
POSE_INPUTS = ("points_obs", "colors_obs", "model_features", "points_model")
POSE_OUTPUTS = ("R", "t_norm", "conf_obs", "pose_confidence")


class EncoderGraph(nn.Module):
    """``DCLNet.encode_model`` as a module: (B, N_Y, 3) x 2 -> (B, N_Y, C)."""

    def __init__(self, net: DCLNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, points_model: torch.Tensor, colors_model: torch.Tensor) -> torch.Tensor:
        return self.net.encode_model(points_model, colors_model)


class PoseGraph(nn.Module):
    """``DCLNet.forward_with_model_features`` reduced to the served outputs.

    Returns R (B, 3, 3), t_norm (B, 3), conf_obs (B, N_X) (ones without a confidence head) and
    pose_confidence (B,). The refinement loop (``net.refine_iters`` steps) is unrolled in the graph.
    """

    def __init__(self, net: DCLNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, points_obs, colors_obs, model_features, points_model):
        out = self.net.forward_with_model_features(points_obs, colors_obs, model_features, points_model)
        conf = out["conf_obs"] if out["conf_obs"] is not None else torch.ones_like(points_obs[..., 0])
        return out["R"], out["t_norm"], conf, out["pose_confidence"]


def check_exportable(net: DCLNet) -> None:
    """Raises ValueError for configurations without an ONNX form (the SVD least-squares head)."""
    if net.cfg.pose_head != "direct":
        raise ValueError(
            f"pose_head={net.cfg.pose_head!r} uses an SVD, which has no ONNX operator; "
            "only pose_head='direct' networks can be exported"
        )


def fold_batchnorm(net: DCLNet) -> DCLNet:
    """Returns an eval-mode copy of net with every BatchNorm folded into the Linear / Conv3d before it."""
    net = copy.deepcopy(net).eval()
    n_folded = 0
    for seq in [m for m in net.modules() if isinstance(m, nn.Sequential)]:
        for i in range(len(seq) - 1):
            a, b = seq[i], seq[i + 1]
            fused: nn.Module
            if isinstance(a, nn.Linear) and isinstance(b, nn.BatchNorm1d):
                fused = fuse_linear_bn_eval(a, b)  # the BN normalises a's last (channel) axis
            elif isinstance(a, nn.Conv3d) and isinstance(b, nn.BatchNorm3d):
                fused = fuse_conv_bn_eval(a, b)
            else:
                continue
            seq[i], seq[i + 1] = fused, nn.Identity()
            n_folded += 1
    left = [n for n, m in net.named_modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    assert not left, f"BatchNorm layers not folded: {left}"
    net.n_folded_batchnorms = n_folded
    return net


def _example(net: DCLNet, batch: int, seed: int = 0) -> dict[str, torch.Tensor]:
    cfg = net.cfg
    g = torch.Generator().manual_seed(seed)
    pm = torch.rand(batch, cfg.n_model, 3, generator=g) - 0.5
    cm = torch.rand(batch, cfg.n_model, 3, generator=g)
    with torch.no_grad():
        mf = net.encode_model(pm, cm)
    return {
        "points_obs": torch.rand(batch, cfg.n_obs, 3, generator=g) - 0.5,
        "colors_obs": torch.rand(batch, cfg.n_obs, 3, generator=g),
        "model_features": mf,
        "points_model": pm,
        "colors_model": cm,
    }


def _export(module: nn.Module, args: tuple, path: Path, inputs, outputs, opset: int, dynamic: bool) -> None:
    module.eval()
    batch = torch.export.Dim("batch", min=1) if dynamic else None
    shapes = tuple({0: batch} for _ in args) if dynamic else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", (FutureWarning, UserWarning, DeprecationWarning))
        logging.getLogger("torch.onnx").setLevel(logging.ERROR)
        with torch.no_grad():
            prog = torch.onnx.export(
                module,
                args,
                input_names=list(inputs),
                output_names=list(outputs),
                opset_version=opset,
                dynamo=True,
                dynamic_shapes=shapes,
                optimize=True,
                verbose=False,
            )
    module.eval()  # the exporter may restore the wrapper's (training) mode recursively
    assert prog is not None  # dynamo=True returns the ONNXProgram (None is the legacy exporter's)
    prog.save(str(path), external_data=False)
    model = onnx.load(str(path))
    got = [i.name for i in model.graph.input]
    if got != list(inputs) or [o.name for o in model.graph.output] != list(outputs):
        raise RuntimeError(
            f"{path.name}: exported inputs {got} / outputs "
            f"{[o.name for o in model.graph.output]}, expected {inputs} / {outputs}"
        )


def export_encoder(net: DCLNet, path, opset: int = DEFAULT_OPSET, dynamic_batch: bool = True) -> Path:
    """Writes object_encoder.onnx for net (BatchNorm folded) and returns its path."""
    path = Path(path)
    folded = fold_batchnorm(net)
    ex = _example(folded, 2 if dynamic_batch else 1)
    _export(
        EncoderGraph(folded),
        (ex["points_model"], ex["colors_model"]),
        path,
        ENCODER_INPUTS,
        ENCODER_OUTPUTS,
        opset,
        dynamic_batch,
    )
    return path


def export_pose(net: DCLNet, path, opset: int = DEFAULT_OPSET, dynamic_batch: bool = True) -> Path:
    """Writes pose.onnx (refinement unrolled inside, BatchNorm folded) and returns its path.

    With dynamic_batch=False the batch axis is fixed to 1.
    """
    check_exportable(net)
    path = Path(path)
    folded = fold_batchnorm(net)
    ex = _example(folded, 2 if dynamic_batch else 1)
    _export(PoseGraph(folded), tuple(ex[k] for k in POSE_INPUTS), path, POSE_INPUTS, POSE_OUTPUTS, opset, dynamic_batch)
    return path


def check_onnx(path) -> dict:
    """Runs ``onnx.checker.check_model(full_check=True)`` and returns a summary of the graph.

    Returns: {"opset", "nodes", "op_counts", "inputs": {name: shape}, "outputs": {name: shape}}.
    Raises onnx.checker.ValidationError / onnx.shape_inference.InferenceError on failure.
    """
    model = onnx.load(str(path))
    onnx.checker.check_model(model, full_check=True)
    counts: dict[str, int] = {}
    for node in model.graph.node:
        counts[node.op_type] = counts.get(node.op_type, 0) + 1

    def shape(v):
        return [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]

    opset = next(o.version for o in model.opset_import if o.domain in ("", "ai.onnx"))
    return {
        "opset": opset,
        "nodes": len(model.graph.node),
        "op_counts": dict(sorted(counts.items())),
        "inputs": {v.name: shape(v) for v in model.graph.input},
        "outputs": {v.name: shape(v) for v in model.graph.output},
    }
