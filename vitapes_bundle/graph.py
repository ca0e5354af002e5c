"""The manifest against the model it describes: the layout of the tactile inputs it declares, and
each ONNX graph's input and output names and shapes (read from the file; no session is built).

Each failure raises BundleError with a message naming the file and the manifest field at fault.
"""

from __future__ import annotations

from pathlib import Path

import onnx

from vitapes_bundle.errors import BundleError
from vitapes_bundle.manifest import MANIFEST, InputEntry, Manifest

__all__ = ["verify_inputs", "verify_onnx"]


def verify_inputs(folder: Path, manifest: Manifest) -> None:
    """The tactile images must fill the declared tactile channels: 3 -> `tactile`; 6 -> `tactile`
    in channels [0, 3) and `tactile_b` in [3, 6) of the same ONNX input."""
    channels = manifest.architecture.tactile_channels
    t, b = manifest.inputs.tactile, manifest.inputs.tactile_b
    where = folder / MANIFEST
    if channels not in (3, 6):
        raise BundleError(f"{where}: 'architecture.tactile_channels' is {channels}; want 3 (one sensor) or 6 (two)")
    if channels == 6 and b is None:
        raise BundleError(
            f"{where}: 'architecture.tactile_channels' is 6 but 'inputs.tactile_b' is missing "
            "(two sensors need both tactile inputs)"
        )
    if channels == 3 and b is not None:
        raise BundleError(f"{where}: 'inputs.tactile_b' is given but 'architecture.tactile_channels' is 3")
    if tuple(t.channels) != (0, 3) or (b is not None and (tuple(b.channels) != (3, 6) or b.onnx_name != t.onnx_name)):
        raise BundleError(
            f"{where}: 'inputs.tactile.channels' must be [0, 3] and 'inputs.tactile_b' must fill "
            "channels [3, 6] of the same ONNX input"
        )
    if tuple(manifest.inputs.visual.channels) != (0, 3):
        raise BundleError(f"{where}: 'inputs.visual.channels' must be [0, 3]")


def _dims(value_info: onnx.ValueInfoProto) -> list[int | str]:
    shape = value_info.type.tensor_type.shape
    return [d.dim_value if d.HasField("dim_value") else (d.dim_param or "?") for d in shape.dim]


def verify_onnx(path: Path, manifest: Manifest) -> None:
    """Input/output names and shapes of the graph against the manifest (no session is built)."""
    model = onnx.load(str(path), load_external_data=False)
    inputs = {i.name: _dims(i) for i in model.graph.input}
    outputs = {o.name: _dims(o) for o in model.graph.output}
    for modality in ("visual", "tactile"):
        entry: InputEntry = getattr(manifest.inputs, modality)
        if entry.onnx_name not in inputs:
            raise BundleError(
                f"{path}: has no input '{entry.onnx_name}' "
                f"(manifest.json 'inputs.{modality}.onnx_name'); inputs are {sorted(inputs)}"
            )
        dims = inputs[entry.onnx_name]
        want_c = manifest.architecture.tactile_channels if modality == "tactile" else 3
        if len(dims) == 4 and isinstance(dims[1], int) and dims[1] != want_c:
            raise BundleError(
                f"{path}: input '{entry.onnx_name}' has {dims[1]} channels; manifest.json "
                f"declares {want_c} ('architecture.tactile_channels' for tactile)"
            )
        if len(dims) != 4 or dims[2:] != list(entry.size) or isinstance(dims[0], int):
            raise BundleError(
                f"{path}: input '{entry.onnx_name}' has shape {dims}; manifest.json "
                f"'inputs.{modality}.size' wants [batch, C, {entry.size[0]}, {entry.size[1]}]"
                " with a dynamic batch"
            )
    wanted = [(manifest.outputs.embedding.onnx_name, manifest.outputs.embedding.dim, "outputs.embedding")]
    wanted += [(h.onnx_name, len(h.labels), f"outputs.heads[{h.name}]") for h in manifest.outputs.heads]
    for name, width, field in wanted:
        if name not in outputs:
            raise BundleError(f"{path}: has no output '{name}' (manifest.json '{field}.onnx_name')")
        if len(outputs[name]) != 2 or outputs[name][1] != width:
            raise BundleError(
                f"{path}: output '{name}' has shape {outputs[name]}; manifest.json '{field}' implies [batch, {width}]"
            )
