"""Static int8 (QDQ) quantisation of pose.onnx, calibrated on synthetic or BOP crops.

Two variants (measured on a 16^3 prototype before this export: a full QDQ pass gained nothing, the many small Q/DQ
pairs ate the int8 speed-up):

- ``mode="full"``: every operator type onnxruntime can quantise, QDQ format;
- ``mode="largest"``: only the largest MatMul / Gemm / Conv nodes, the fewest that cover
  ``coverage`` of the graph's FLOPs (counted by ``dclpose.export.flops``).

Weights are int8 per channel, activations uint8, MinMax calibration. Whether int8 ships is decided
from the latency bench (``bench/export_latency.py``) and the int8 parity report on the trained
model, not here.

Calibration inputs (batch 1, the pose graph's inputs by name):
- ``synthetic_calibration``: each object's cached points seen from random poses (camera-facing
  half, 2 mm noise in normalised units), with its cached features;
- ``bop_calibration``: real crops of a BOP split through ``dclpose.core.preprocess.preprocess_crop``.
"""

from __future__ import annotations

import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
from onnxruntime.quantization import CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType, quantize_static
from onnxruntime.quantization.shape_inference import quant_pre_process

from dclpose.core.feature_cache import ObjectFeatures
from dclpose.export.flops import node_flops
from dclpose.export.parity import make_inputs

MODES = ("full", "largest")
LARGE_OPS = ("MatMul", "Gemm", "Conv")


@dataclass(frozen=True)
class QuantizeInfo:
    mode: str
    nodes_quantized: int  # MatMul/Gemm/Conv nodes selected (all of them for "full")
    flops_fraction: float  # of the graph's MatMul/Gemm/Conv FLOPs in the selected nodes
    calibration_samples: int
    bytes_fp32: int
    bytes_int8: int


class _Reader(CalibrationDataReader):
    def __init__(self, samples: Sequence[dict[str, np.ndarray]], names: Sequence[str]) -> None:
        self._it = iter([{n: np.ascontiguousarray(s[n], np.float32) for n in names} for s in samples])

    def get_next(self):
        return next(self._it, None)


def synthetic_calibration(
    entries: Sequence[ObjectFeatures], n_obs: int, n_samples: int = 64, seed: int = 0
) -> list[dict[str, np.ndarray]]:
    """Returns n_samples batch-1 pose inputs from the objects' cached points and features."""
    if not entries:
        raise ValueError("synthetic calibration needs at least one object")
    out = []
    for i in range(n_samples):
        e = entries[i % len(entries)]
        x = make_inputs("fixed", 1, n_obs, e.n_points, seed=seed * 100003 + i, model_clouds=[(e.points_norm, e.colors)])
        out.append(
            {
                "points_obs": x["points_obs"],
                "colors_obs": x["colors_obs"],
                "model_features": e.features[None],
                "points_model": x["points_model"],
            }
        )
    return out


def bop_calibration(
    root, split: str, entries: Sequence[ObjectFeatures], n_obs: int, n_samples: int = 64, seed: int = 0
) -> list[dict[str, np.ndarray]]:
    """Returns up to n_samples batch-1 pose inputs from real crops of a BOP split (evenly spaced)."""
    from dclpose.core.preprocess import PreprocessError, preprocess_crop
    from dclpose.model.crops import extract_crops  # export-side only: reads the BOP split

    by_id = {e.obj_id: e for e in entries}
    crops = extract_crops(Path(root), split, obj_ids=sorted(by_id), progress=False)
    if not crops:
        raise ValueError(f"no usable crops of objects {sorted(by_id)} in {root}/{split}")
    pick = np.linspace(0, len(crops) - 1, min(n_samples, len(crops))).round().astype(int)
    out = []
    for k, i in enumerate(pick):
        c, e = crops[i], by_id[crops[i].obj_id]
        try:
            obs = preprocess_crop(
                c.rgb,
                c.depth,
                c.depth_scale_mm,
                c.mask_visib,
                c.K,
                e.diameter_m,
                n_obs,
                crop_offset_xy=c.offset_xy,
                seed=seed + k,
            )
        except PreprocessError:
            continue
        out.append(
            {
                "points_obs": obs.points_norm[None],
                "colors_obs": obs.colors[None],
                "model_features": e.features[None],
                "points_model": e.points_norm[None],
            }
        )
    return out


def select_largest_nodes(model: onnx.ModelProto, coverage: float) -> tuple[list[str], float]:
    """Returns (names of the fewest MatMul/Gemm/Conv nodes covering `coverage` of their FLOPs, fraction)."""
    counted, _ = node_flops(model, batch=1)
    counted = sorted(counted, key=lambda n: -n.flops)
    total = sum(n.flops for n in counted) or 1.0
    names, acc = [], 0.0
    for n in counted:
        if acc >= coverage * total:
            break
        names.append(n.name)
        acc += n.flops
    return names, acc / total


def quantize_pose(
    fp32_path, out_path, calibration: Sequence[dict[str, np.ndarray]], mode: str = "largest", coverage: float = 0.8
) -> QuantizeInfo:
    """Writes a static-QDQ int8 copy of a pose graph and returns what was quantised.

    Args:
        fp32_path, out_path: the float graph and the int8 graph to write.
        calibration: batch-1 input dicts (``synthetic_calibration`` / ``bop_calibration``).
        mode: "full" or "largest" (module docstring); coverage: FLOP fraction for "largest".
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if not calibration:
        raise ValueError("quantize_pose needs calibration samples")
    fp32_path, out_path = Path(fp32_path), Path(out_path)
    names = [i.name for i in onnx.load(str(fp32_path)).graph.input]
    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        # Shape inference only: ORT's optimiser would fuse nodes into contrib ops (renaming them).
        quant_pre_process(str(fp32_path), str(pre), skip_optimization=True, skip_symbolic_shape=True)
        model = onnx.load(str(pre))
        counted, _ = node_flops(model, batch=1)
        if mode == "largest":
            nodes, fraction = select_largest_nodes(model, coverage)
            op_types = list(LARGE_OPS)
        else:
            nodes, fraction, op_types = None, 1.0, None
        quantize_static(
            str(pre),
            str(out_path),
            _Reader(calibration, names),
            quant_format=QuantFormat.QDQ,
            op_types_to_quantize=op_types,
            nodes_to_quantize=nodes,
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            calibrate_method=CalibrationMethod.MinMax,
            extra_options={"ActivationSymmetric": False, "WeightSymmetric": True},
        )
    n_sel = len(nodes) if nodes is not None else len(counted)
    return QuantizeInfo(
        mode, n_sel, float(fraction), len(calibration), fp32_path.stat().st_size, out_path.stat().st_size
    )
