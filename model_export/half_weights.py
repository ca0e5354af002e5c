"""Weights stored as float16 in model.onnx, computed in float32: half the file, the same speed.

`export --half-weights` first rounds the torch model's large float tensors to the values float16
can hold (round_to_half), exports as usual, then stores each float32 initializer whose values are
exactly float16 values as a float16 initializer `NAME.fp16` followed by `Cast(to=FLOAT) -> NAME`
(store_half). The consumers keep their inputs, the Cast is exact, and ONNX Runtime and OpenVINO
fold it when they load the model, so the graph computes exactly what the rounded torch model does
(the exporter's parity check holds as for any bundle) at fp32 speed and memory. What changes is the
model: rounding moves the logits by about 1e-3, so a bundle exported so is evaluated as itself.

Tools that read weights from the graph (`from-onnx`, the int8 quantisers) take the float32 graph
back first (expand_half): the exact graph the exporter wrote from the rounded model.
"""

from __future__ import annotations

import logging
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

if TYPE_CHECKING:
    import torch

logger = logging.getLogger(__name__)

# Smaller tensors (biases, norms, the CLS token) stay float32: rounding them would save nothing.
MIN_ELEMENTS = 1024
SUFFIX = ".fp16"


def round_to_half(model: torch.nn.Module) -> float:
    """Round every float32 parameter and buffer of >= MIN_ELEMENTS elements to float16's values, in
    place; returns the largest change."""
    import torch  # here: the quantisers use this module where only ONNX is needed

    worst = 0.0
    with torch.no_grad():
        for tensor in model.state_dict().values():  # shares storage with the parameters and buffers
            if tensor.dtype == torch.float32 and tensor.numel() >= MIN_ELEMENTS:
                rounded = tensor.half().float()
                worst = max(worst, float((rounded - tensor).abs().max()))
                tensor.copy_(rounded)
    return worst


def _exactly_half(values: np.ndarray) -> bool:
    with np.errstate(over="ignore"):
        return bool(np.array_equal(values.astype(np.float16).astype(np.float32), values))


def store_half(path: Path) -> dict[str, int]:
    """Rewrite the ONNX file at `path` with its float16-exact weights stored as float16; returns
    how many tensors and bytes went to float16 and how many float32 bytes stayed."""
    proto = onnx.load(str(path))
    kept, casts, report = [], [], {"tensors_half": 0, "bytes_half": 0, "bytes_float32": 0}
    for init in proto.graph.initializer:
        values = numpy_helper.to_array(init)
        if init.data_type != TensorProto.FLOAT or values.size < MIN_ELEMENTS:
            kept.append(init)
            continue
        if not _exactly_half(values):  # a tensor the exporter computed from others: keep it exact
            report["bytes_float32"] += values.nbytes
            kept.append(init)
            continue
        kept.append(numpy_helper.from_array(values.astype(np.float16), init.name + SUFFIX))
        casts.append(helper.make_node("Cast", [init.name + SUFFIX], [init.name], to=TensorProto.FLOAT))
        report["tensors_half"] += 1
        report["bytes_half"] += values.nbytes // 2
    del proto.graph.initializer[:]
    proto.graph.initializer.extend(kept)
    nodes = list(proto.graph.node)
    del proto.graph.node[:]
    proto.graph.node.extend([*casts, *nodes])  # a Cast comes before every node that reads its output
    onnx.checker.check_model(proto, full_check=True)
    onnx.save(proto, str(path))
    logger.info("stored %d weights as float16 in %s (%s)", report["tensors_half"], path, report)
    return report


def _half_casts(proto: onnx.ModelProto) -> dict[str, onnx.NodeProto]:
    """Cast output name -> the Cast node, for each Cast that store_half wrote."""
    halves = {t.name for t in proto.graph.initializer if t.data_type == TensorProto.FLOAT16}
    return {
        n.output[0]: n
        for n in proto.graph.node
        if n.op_type == "Cast" and n.input[0] in halves and n.input[0] == n.output[0] + SUFFIX
    }


def has_half_weights(proto: onnx.ModelProto) -> bool:
    return bool(_half_casts(proto))


def expand_half(proto: onnx.ModelProto) -> onnx.ModelProto:
    """The float32 graph of a model store_half wrote (a model without half weights comes back as it is)."""
    casts = _half_casts(proto)
    if not casts:
        return proto
    out = onnx.ModelProto()
    out.CopyFrom(proto)
    inits = []
    for init in out.graph.initializer:
        name = init.name.removesuffix(SUFFIX)
        if name in casts and init.name == name + SUFFIX:
            init = numpy_helper.from_array(numpy_helper.to_array(init).astype(np.float32), name)
        inits.append(init)
    del out.graph.initializer[:]
    out.graph.initializer.extend(inits)
    nodes = [n for n in out.graph.node if not (n.op_type == "Cast" and n.output[0] in casts)]
    del out.graph.node[:]
    out.graph.node.extend(nodes)
    return out


@contextmanager
def float32_path(src: Path) -> Iterator[Path]:
    """`src` itself, or for a model with half weights its float32 graph in a temporary file (for
    tools that take a path: ONNX Runtime's quantisers look for weights among the initializers)."""
    proto = onnx.load(str(src))
    if not has_half_weights(proto):
        yield src
        return
    with tempfile.TemporaryDirectory(prefix="float32-") as scratch:
        path = Path(scratch) / src.name
        onnx.save(expand_half(proto), str(path))
        yield path
