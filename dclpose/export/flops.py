"""FLOPs of an ONNX graph counted from its MatMul / Gemm / Conv shapes (one multiply-add = 2 FLOPs).

Only these three operators are counted (they are > 95 % of DCL-Net's arithmetic); elementwise ops,
reductions and gathers are ignored. Shapes come from ONNX shape inference after fixing the batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import onnx
from onnx import shape_inference

COUNTED = ("MatMul", "Gemm", "Conv")


@dataclass(frozen=True)
class NodeFlops:
    name: str
    op_type: str
    flops: float  # for the whole batch the counts were made at


def _fixed_batch(model: onnx.ModelProto, batch: int) -> onnx.ModelProto:
    m = onnx.ModelProto()
    m.CopyFrom(model)
    for v in list(m.graph.input) + list(m.graph.output):
        dims = v.type.tensor_type.shape.dim
        if len(dims) and dims[0].dim_param:
            dims[0].ClearField("dim_param")
            dims[0].dim_value = batch
    del m.graph.value_info[:]  # re-infer with the fixed batch
    return shape_inference.infer_shapes(m, data_prop=True)


def _shapes(model: onnx.ModelProto) -> dict[str, tuple]:
    out = {}
    for v in list(model.graph.input) + list(model.graph.value_info) + list(model.graph.output):
        dims = v.type.tensor_type.shape.dim
        if all(d.HasField("dim_value") for d in dims):
            out[v.name] = tuple(d.dim_value for d in dims)
    for init in model.graph.initializer:
        out[init.name] = tuple(init.dims)
    return out


def _attr(node, name, default):
    for a in node.attribute:
        if a.name == name:
            return onnx.helper.get_attribute_value(a)
    return default


def node_flops(model_or_path, batch: int = 1) -> tuple[list[NodeFlops], list[str]]:
    """Returns (counted nodes, names of MatMul/Gemm/Conv nodes whose shapes were unknown)."""
    model = onnx.load(str(model_or_path)) if not isinstance(model_or_path, onnx.ModelProto) else model_or_path
    shapes = _shapes(_fixed_batch(model, batch))
    counted, unknown = [], []
    for node in model.graph.node:
        if node.op_type not in COUNTED:
            continue
        a, b = shapes.get(node.input[0]), shapes.get(node.input[1])
        y = shapes.get(node.output[0])
        if a is None or b is None or y is None:
            unknown.append(node.name)
            continue
        if node.op_type == "MatMul":
            k = a[-1] if len(a) > 1 else a[0]
            flops = 2.0 * np.prod(y, dtype=np.float64) * k
        elif node.op_type == "Gemm":
            k = a[0] if _attr(node, "transA", 0) else a[-1]
            flops = 2.0 * np.prod(y, dtype=np.float64) * k
        else:  # Conv: weight (C_out, C_in / group, k...)
            flops = 2.0 * np.prod(y, dtype=np.float64) * np.prod(b[1:], dtype=np.float64)
        counted.append(NodeFlops(node.name, node.op_type, float(flops)))
    return counted, unknown


def graph_flops(model_or_path, batch: int = 1) -> float:
    """Returns the MatMul + Gemm + Conv FLOPs of one run at this batch size."""
    counted, _ = node_flops(model_or_path, batch)
    return float(sum(n.flops for n in counted))
