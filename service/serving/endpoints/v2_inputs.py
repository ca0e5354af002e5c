"""A KServe v2 request's inputs against the model, for HTTP and gRPC alike: which tensors, of what
datatype and shape, and the `Work` they make.

Two forms are accepted, one per request:
- **preprocessed**: FP32 `visual` and `tactile` [B, C, H, W], normalised as /model's manifest says
  (the client subtracts the sensor's frame);
- **raw frames**: `visual_raw`, `tactile_raw` (and `tactile_b_raw` for a 6-channel bundle), each
  UINT8 [B, H, W, 3] RGB of any size within the image limits, or BYTES [B] holding encoded JPEG/PNG.
  The server preprocesses them as /predict does, the sensor's frame subtracted; the request
  parameter `sensor` names the sensor (else the training sensor's frame).

The transports only say where each input's values are (`InputTensor.read`) and how many they hold;
everything the model decides is checked here, before admission's reservation and without reading
a value.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from service.errors import BadTensor, TooManyPairs
from service.serving.caller import lane_of
from service.serving.endpoint import Work
from service.serving.loaded import Loaded
from service.serving.preprocessor import RawPair
from vitapes_bundle.preprocess import ImageLimits

RAW_SUFFIX = "_raw"
RAW_DATATYPES = ("UINT8", "BYTES")
Offload = Callable[[Callable[[], Any]], Awaitable[Any]]  # runs a reader off the event loop


@dataclass(frozen=True)
class InputTensor:
    """One input as a transport received it. `read()` -> its values: a numpy array of `shape` for
    FP32 and UINT8, a list of bytes objects (one per element) for BYTES."""

    name: str
    datatype: str
    shape: tuple[int, ...]
    read: Callable[[], Any]


def raw_name(field: str) -> str:
    return field + RAW_SUFFIX


def plan(
    loaded: Loaded,
    inputs: list[InputTensor],
    parameters: dict[str, Any],
    max_pairs: int,
    limits: ImageLimits,
    offload: Offload,
) -> Work:
    """Check the inputs against the model -> the request's Work (its decode reads the values off
    the event loop through `offload`; its priority is the request's `priority` parameter, if any).
    Raises BadTensor or TooManyPairs, naming the input."""
    priority = parameters.get("priority")
    if priority is not None:  # a string or not: a value outside the lanes is the client's mistake
        priority = lane_of(priority, "parameters.priority")
    by_name = {t.name: t for t in inputs}
    if len(by_name) != len(inputs):
        raise BadTensor("an input is given twice; give each input once")
    fields = loaded.bundle.pair_fields
    if any(raw_name(f) in by_name for f in fields):
        work = _raw_work(loaded, by_name, parameters, max_pairs, limits, offload)
    else:
        work = _tensor_work(loaded, by_name, max_pairs, offload)
    return dataclasses.replace(work, priority=priority)


def _tensor_work(loaded: Loaded, by_name: dict[str, InputTensor], max_pairs: int, offload: Offload) -> Work:
    """The preprocessed form: FP32 [B, C, H, W] per graph input."""
    signature = loaded.bundle.signature
    wanted = {entry.name: modality for modality, entry in signature.inputs.items()}
    _refuse_unknown(by_name, set(wanted), loaded)
    batch = set()
    for entry in signature.inputs.values():
        t = by_name.get(entry.name)
        if t is None:
            names = " and ".join(f"'{n}'" for n in signature.input_names.values())
            raw = " and ".join(f"'{raw_name(f)}'" for f in loaded.bundle.pair_fields)
            raise BadTensor(f"input '{entry.name}' is missing; the model takes {names} (or raw frames: {raw})")
        if t.datatype != "FP32":
            raise BadTensor(
                f"input '{t.name}' has datatype {t.datatype}; it takes FP32 (raw frames go in {t.name}_raw)"
            )
        want = list(entry.shape)
        if len(t.shape) != 4 or list(t.shape[1:]) != want or t.shape[0] < 1:
            raise BadTensor(
                f"input '{t.name}' has shape {list(t.shape)}; want [B, {want[0]}, {want[1]}, {want[2]}] "
                "(preprocessed as /model's manifest says)"
            )
        batch.add(t.shape[0])
    count = _one_batch(batch, signature.input_names.values(), max_pairs)

    def read_all() -> dict[str, np.ndarray]:
        out = {}
        for name, modality in wanted.items():
            arr = by_name[name].read()
            if not np.isfinite(arr).all():
                raise BadTensor(f"input '{name}' contains NaN or infinity")
            out[modality] = np.ascontiguousarray(arr, dtype=np.float32)
        return out

    async def decode(start: int, stop: int, _lane: str) -> dict[str, np.ndarray]:
        arrays = await offload(read_all)
        return {k: v[start:stop] for k, v in arrays.items()}

    return Work(count, decode)


def _raw_work(
    loaded: Loaded,
    by_name: dict[str, InputTensor],
    parameters: dict[str, Any],
    max_pairs: int,
    limits: ImageLimits,
    offload: Offload,
) -> Work:
    """The raw form: each pair's frames, preprocessed by the server as /predict's."""
    fields = loaded.bundle.pair_fields
    names = [raw_name(f) for f in fields]
    _refuse_unknown(by_name, set(names), loaded)
    batch = set()
    for name in names:
        t = by_name.get(name)
        if t is None:
            given = " and ".join(f"'{n}'" for n in names)
            raise BadTensor(f"input '{name}' is missing; raw frames are {given}, one frame each per pair")
        if t.datatype not in RAW_DATATYPES:
            raise BadTensor(
                f"input '{name}' has datatype {t.datatype}; raw frames are UINT8 [B, H, W, 3] RGB "
                "or BYTES [B] holding encoded JPEG/PNG"
            )
        if t.datatype == "UINT8":
            if len(t.shape) != 4 or t.shape[3] != 3 or min(t.shape) < 1:
                raise BadTensor(f"input '{name}' has shape {list(t.shape)}; UINT8 frames are [B, H, W, 3] RGB")
            limits.check_pixels(t.shape[2], t.shape[1], f"input '{name}'")
        elif len(t.shape) != 1 or t.shape[0] < 1:
            raise BadTensor(f"input '{name}' has shape {list(t.shape)}; BYTES frames are [B], one image each")
        batch.add(t.shape[0])
    count = _one_batch(batch, names, max_pairs)
    sensor = parameters.get("sensor")
    if sensor is not None and not isinstance(sensor, str):
        raise BadTensor(f"parameter 'sensor' is {sensor!r}; give the sensor's name as a string")

    def read_pairs() -> list[RawPair]:
        frames = {f: _frames(by_name[raw_name(f)]) for f in fields}
        return [RawPair(**{f: frames[f][i] for f in fields}, sensor=sensor) for i in range(count)]

    async def decode(start: int, stop: int, lane: str) -> dict[str, np.ndarray]:
        pairs = await offload(read_pairs)
        return await loaded.preprocessor.tensors(pairs[start:stop], lane)

    return Work(count, decode)


def _frames(t: InputTensor) -> list[bytes] | np.ndarray:
    values = t.read()
    if t.datatype == "BYTES":
        if len(values) != t.shape[0]:
            raise BadTensor(f"input '{t.name}' holds {len(values)} images; shape {list(t.shape)} needs {t.shape[0]}")
        return [bytes(v) for v in values]
    return np.ascontiguousarray(values, dtype=np.uint8)


def _refuse_unknown(by_name: dict[str, InputTensor], known: set[str], loaded: Loaded) -> None:
    unknown = sorted(set(by_name) - known)
    if unknown:
        fields = loaded.bundle.pair_fields
        preprocessed = ", ".join(f"'{n}'" for n in loaded.bundle.signature.input_names.values())
        raw = ", ".join(f"'{raw_name(f)}'" for f in fields)
        raise BadTensor(
            f"input '{unknown[0]}' is not one this model takes: send {preprocessed} (FP32, preprocessed) "
            f"or {raw} (raw frames), not both"
        )


def _one_batch(batch: set[int], names: Any, max_pairs: int) -> int:
    if len(batch) != 1:
        given = " and ".join(f"'{n}'" for n in names)
        raise BadTensor(f"inputs {given} need the same batch size")
    count = batch.pop()
    if count > max_pairs:
        raise TooManyPairs(f"batch of {count} in one request; the limit is {max_pairs}")
    return count


def check_outputs(loaded: Loaded, wanted: list[str]) -> list[str]:
    """The outputs asked for (all, in the model's order, if none), checked before computing."""
    names = loaded.bundle.signature.output_names
    unknown = [n for n in wanted if n not in names]
    if unknown:
        raise BadTensor(f"unknown output {unknown[0]!r}; outputs are {sorted(names)}")
    return wanted or list(names)


def check_count(name: str, shape: tuple[int, ...], given: int, where: str) -> None:
    """A numeric input's values against its shape, before they are read."""
    values = int(np.prod(shape)) if shape else 0
    if given != values:
        raise BadTensor(f"input '{name}': {where} holds {given} values; shape {list(shape)} needs {values}")


def split_bytes(blob: bytes | memoryview, name: str) -> list[bytes]:
    """Triton's serialised BYTES tensor: each element a 4-byte little-endian length, then its bytes."""
    out, at, end = [], 0, len(blob)
    view = memoryview(blob)
    while at < end:
        if at + 4 > end:
            raise BadTensor(f"input '{name}': BYTES data ends inside an element's 4-byte length")
        size = int.from_bytes(view[at : at + 4], "little")
        at += 4
        if at + size > end:
            raise BadTensor(f"input '{name}': a BYTES element of {size} bytes runs past the data's end")
        out.append(bytes(view[at : at + size]))
        at += size
    return out
