"""KServe v2 / Open Inference Protocol endpoints, with Triton's binary tensor extension, so the
official `tritonclient[http]` client works. Tensors are the model's preprocessed inputs; requests
go through the same batcher as /predict.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import numpy as np
from fastapi import APIRouter, Request, Response
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from service.api import auth
from service.api.http_errors import ERROR_RESPONSES
from service.api.offload import read_body, run_sized
from service.api.parsing import body_errors
from service.api.schemas import JsonInt
from service.errors import BadTensor, TooManyPairs, UnknownModel
from service.serving import request_context
from service.serving.request_path import RequestPath, Work
from service.serving.state import AppState, Loaded

BINARY_HEADER = "inference-header-content-length"
PLATFORMS = {"onnxruntime": "onnxruntime_onnx", "openvino": "openvino"}  # Triton's names of the backends
DTYPES = {"FP32": np.float32}


class InferTensor(BaseModel):
    model_config = ConfigDict(strict=True)
    name: str
    shape: list[JsonInt]
    datatype: str
    parameters: dict[str, Any] | None = None
    data: list[Any] | None = None


class RequestedOutput(BaseModel):
    model_config = ConfigDict(strict=True)
    name: str
    parameters: dict[str, Any] | None = None


class InferRequest(BaseModel):
    model_config = ConfigDict(strict=True)
    id: str | None = None
    parameters: dict[str, Any] | None = None
    inputs: list[InferTensor] = Field(min_length=1)
    outputs: list[RequestedOutput] | None = None


@dataclass(frozen=True)
class TensorSource:
    """Where an input's values are: binary bytes [start, stop) of the body, or the JSON `data` list."""

    modality: str
    tensor: InferTensor
    binary: tuple[int, int] | None


def parse_infer_header(body: bytes | bytearray, header_length: str | None) -> tuple[InferRequest, int]:
    """-> the JSON request and where its binary tensor data starts (Inference-Header-Content-Length)."""
    json_len = len(body)
    if header_length is not None:
        if not header_length.isdigit() or int(header_length) > len(body):
            raise BadTensor("Inference-Header-Content-Length is not a valid length for this body")
        json_len = int(header_length)
    try:
        return InferRequest.model_validate_json(body[:json_len]), json_len
    except ValidationError as exc:
        raise body_errors(exc) from None


def plan_inputs(
    loaded: Loaded, req: InferRequest, offset: int, body_len: int, max_pairs: int
) -> tuple[int, list[TensorSource]]:
    """Check names, datatypes, shapes and binary sizes against the model, without touching values
    -> the batch size and where each input's values are. Cheap: it runs before admission."""
    signature = loaded.bundle.signature
    by_name = {t.name: t for t in req.inputs}
    sources, batch = [], set()
    for given in req.inputs:
        if given.datatype not in DTYPES:
            raise BadTensor(f"input '{given.name}' has datatype {given.datatype}; only FP32 is accepted")
    for modality, entry in signature.inputs.items():
        t = by_name.get(entry.name)
        if t is None:
            names = " and ".join(f"'{n}'" for n in signature.input_names.values())
            raise BadTensor(f"input '{entry.name}' is missing; the model takes {names}")
        want = list(entry.shape)
        if len(t.shape) != 4 or t.shape[1:] != want or t.shape[0] < 1:
            raise BadTensor(
                f"input '{t.name}' has shape {t.shape}; want [B, {want[0]}, {want[1]}, {want[2]}] "
                "(preprocessed as /model's manifest says)"
            )
        batch.add(t.shape[0])
        sources.append(TensorSource(modality, t, None))
    if len(batch) != 1:
        raise BadTensor("inputs 'visual' and 'tactile' need the same batch size")
    count = batch.pop()
    outputs = signature.output_names
    unknown = [o.name for o in req.outputs or [] if o.name not in outputs]
    if unknown:  # before computing, not after
        raise BadTensor(f"unknown output {unknown[0]!r}; outputs are {sorted(outputs)}")
    if count > max_pairs:
        raise TooManyPairs(f"batch of {count} in one request; the limit is {max_pairs}")
    return count, _binary_ranges(req, sources, offset, body_len)


def _binary_ranges(req: InferRequest, sources: list[TensorSource], offset: int, body_len: int) -> list[TensorSource]:
    """Binary tensors follow the JSON header in the order of `inputs`, unused ones included."""
    ranges = {}
    for t in req.inputs:
        size = (t.parameters or {}).get("binary_data_size")
        if size is None:
            continue
        count = int(np.prod(t.shape)) if t.shape else 0
        if not isinstance(size, int) or size != count * 4 or offset + size > body_len:
            raise BadTensor(f"input '{t.name}': binary_data_size {size} does not fit shape {t.shape}")
        ranges[t.name] = (offset, offset + size)
        offset += size
    out = []
    for s in sources:
        if s.tensor.name not in ranges and s.tensor.data is None:
            raise BadTensor(f"input '{s.tensor.name}' has neither 'data' nor binary data")
        out.append(TensorSource(s.modality, s.tensor, ranges.get(s.tensor.name)))
    return out


def decode_inputs(body: bytes | bytearray, sources: list[TensorSource]) -> dict[str, np.ndarray]:
    """The checked inputs' values -> {"visual", "tactile"} float32 arrays (B, 3, H, W)."""
    out = {}
    for s in sources:
        t = s.tensor
        if s.binary is not None:
            arr = np.frombuffer(body[s.binary[0] : s.binary[1]], dtype="<f4").reshape(t.shape)
        else:
            try:
                arr = np.asarray(t.data, dtype=np.float32).reshape(t.shape)
            except (ValueError, TypeError):
                raise BadTensor(f"input '{t.name}': data does not match shape {t.shape}") from None
        if not np.isfinite(arr).all():
            raise BadTensor(f"input '{t.name}' contains NaN or infinity")
        out[s.modality] = np.ascontiguousarray(arr, dtype=np.float32)
    return out


def encode_response(model: str, version: str, req: InferRequest, outputs: dict[str, np.ndarray]) -> Response:
    wanted = [o.name for o in req.outputs] if req.outputs else list(outputs)
    unknown = [n for n in wanted if n not in outputs]
    if unknown:
        raise BadTensor(f"unknown output {unknown[0]!r}; outputs are {sorted(outputs)}")
    binary_default = bool((req.parameters or {}).get("binary_data_output", False))
    flags = {o.name: bool((o.parameters or {}).get("binary_data", binary_default)) for o in req.outputs or []}
    head: dict[str, Any] = {"model_name": model, "model_version": version, "outputs": []}
    context = request_context.current()
    request_id = req.id if req.id is not None else context.id if context is not None else None
    if request_id is not None:
        head["id"] = request_id  # the client's id, else the request's X-Request-ID
    blobs = []
    for name in wanted:
        arr = np.ascontiguousarray(outputs[name], dtype="<f4")
        entry: dict[str, Any] = {"name": name, "datatype": "FP32", "shape": list(arr.shape)}
        if flags.get(name, binary_default):
            blob = arr.tobytes()
            entry["parameters"] = {"binary_data_size": len(blob)}
            blobs.append(blob)
        else:
            entry["data"] = arr.ravel().tolist()
        head["outputs"].append(entry)
    header = json.dumps(head).encode()
    if not blobs:
        return Response(header, media_type="application/json")
    return Response(
        header + b"".join(blobs),
        media_type="application/octet-stream",
        headers={"Inference-Header-Content-Length": str(len(header))},
    )


def router(state: AppState, path: RequestPath) -> APIRouter:
    r = APIRouter(prefix="/v2", tags=["kserve-v2"])
    reads = auth.reads(state.settings)  # the health and readiness probes stay open

    def model_for(name: str) -> Loaded:
        loaded = state.require()
        if name != loaded.bundle.name:
            raise UnknownModel(f"no model named {name!r}; this server serves {loaded.bundle.name!r}")
        return loaded

    @r.get("", dependencies=reads)
    async def server_metadata() -> dict[str, Any]:
        return {"name": "vitapes", "version": "1", "extensions": ["binary_tensor_data"]}

    @r.get("/health/live")
    async def v2_live() -> dict[str, Any]:
        return {"live": True}

    @r.get("/health/ready", responses={503: ERROR_RESPONSES[503]})
    async def v2_ready() -> dict[str, Any]:
        state.require_ready()
        return {"ready": True}

    @r.get("/models/{name}", responses=ERROR_RESPONSES, dependencies=reads)
    async def model_metadata(name: str) -> dict[str, Any]:
        loaded = model_for(name)
        m, signature = loaded.bundle.manifest, loaded.bundle.signature
        inputs = [{"name": t.name, "datatype": "FP32", "shape": [-1, *t.shape]} for t in signature.inputs.values()]
        outputs = [{"name": t.name, "datatype": "FP32", "shape": [-1, *t.shape]} for t in signature.outputs]
        return {
            "name": m.name,
            "versions": [m.version],
            "platform": PLATFORMS.get(loaded.choice.runtime, loaded.choice.runtime),  # the runtime serving it
            "inputs": inputs,
            "outputs": outputs,
        }

    @r.get("/models/{name}/ready", responses=ERROR_RESPONSES)
    async def model_ready(name: str) -> dict[str, Any]:
        model_for(name)
        return {"name": name, "ready": True}

    @r.post(
        "/models/{name}/infer",
        responses=ERROR_RESPONSES,
        dependencies=reads,
        openapi_extra={
            "requestBody": {
                "required": True,
                "content": {"application/json": {"schema": {"$ref": "#/components/schemas/InferRequest"}}},
            }
        },
    )
    async def infer(name: str, request: Request) -> Response:
        """FP32 tensors `visual` and `tactile` [B, 3, H, W], preprocessed as /model says -> the
        embedding and the logits of each head. Triton's binary tensor extension is accepted too
        (what `tritonclient[http]` sends): the JSON header, then the raw little-endian tensors,
        with the header's length in `Inference-Header-Content-Length`."""
        loaded, started = path.admit()
        if name != loaded.bundle.name:
            raise UnknownModel(f"no model named {name!r}; this server serves {loaded.bundle.name!r}")
        with state.tracing.span("parse"):
            body = await read_body(request)
            req, offset = await run_sized(len(body), parse_infer_header, body, request.headers.get(BINARY_HEADER))
            count, sources = plan_inputs(loaded, req, offset, len(body), state.settings.max_pairs_per_request)

        async def decode(start: int, stop: int) -> dict[str, np.ndarray]:
            arrays = await run_sized(len(body), decode_inputs, body, sources)
            return {k: v[start:stop] for k, v in arrays.items()}

        done = await path.compute(request, loaded, Work(count, decode), started)
        path.served("/v2/infer", done)
        with state.tracing.span("encode"):
            return encode_response(name, loaded.bundle.manifest.version, req, done.outputs)

    return r
