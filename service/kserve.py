"""KServe v2 / Open Inference Protocol endpoints, with Triton's binary tensor extension, so the
official `tritonclient[http]` client works. Tensors are the model's preprocessed inputs; requests
go through the same batcher as /predict.
"""

from __future__ import annotations

import json
import time
from typing import Any

import numpy as np
from fastapi import APIRouter, Request, Response
from pydantic import BaseModel, Field, ValidationError

from service.bundle import Manifest
from service.dispatch import request_timeout_s, submit
from service.errors import BadTensor, TooManyPairs, UnknownModel
from service.http_errors import ERROR_RESPONSES
from service.offload import read_body, run_sized
from service.state import AppState, Loaded

BINARY_HEADER = "inference-header-content-length"
DTYPES = {"FP32": np.float32}


class InferTensor(BaseModel):
    name: str
    shape: list[int]
    datatype: str
    parameters: dict[str, Any] | None = None
    data: list[Any] | None = None


class RequestedOutput(BaseModel):
    name: str
    parameters: dict[str, Any] | None = None


class InferRequest(BaseModel):
    id: str | None = None
    parameters: dict[str, Any] | None = None
    inputs: list[InferTensor] = Field(min_length=1)
    outputs: list[RequestedOutput] | None = None


def parse_infer_body(body: bytes | bytearray, header_length: str | None) -> tuple[InferRequest, dict[str, np.ndarray]]:
    """JSON (optionally followed by binary tensor data) -> request and input arrays by name."""
    json_len = len(body)
    if header_length is not None:
        if not header_length.isdigit() or int(header_length) > len(body):
            raise BadTensor("Inference-Header-Content-Length is not a valid length for this body")
        json_len = int(header_length)
    try:
        req = InferRequest.model_validate_json(body[:json_len])
    except ValidationError as exc:
        first = exc.errors()[0]
        raise BadTensor(f"infer request {'.'.join(map(str, first['loc']))}: {first['msg']}") from None
    offset = json_len
    arrays = {}
    for t in req.inputs:
        if t.datatype not in DTYPES:
            raise BadTensor(f"input '{t.name}' has datatype {t.datatype}; only FP32 is accepted")
        count = int(np.prod(t.shape)) if t.shape else 0
        size = (t.parameters or {}).get("binary_data_size")
        if size is not None:
            if size != count * 4 or offset + size > len(body):
                raise BadTensor(f"input '{t.name}': binary_data_size {size} does not fit shape {t.shape}")
            arr = np.frombuffer(body[offset:offset + size], dtype="<f4").reshape(t.shape)
            offset += size
        else:
            if t.data is None:
                raise BadTensor(f"input '{t.name}' has neither 'data' nor binary data")
            try:
                arr = np.asarray(t.data, dtype=np.float32).reshape(t.shape)
            except (ValueError, TypeError):
                raise BadTensor(f"input '{t.name}': data does not match shape {t.shape}") from None
        arrays[t.name] = arr
    return req, arrays


def channels_of(m: Manifest, modality: str) -> int:
    """Channels of the ONNX input: 3 for visual; 3 or 6 (two stacked sensors) for tactile."""
    return m.architecture.tactile_channels if modality == "tactile" else 3


def check_inputs(loaded: Loaded, arrays: dict[str, np.ndarray], max_pairs: int) -> dict[str, np.ndarray]:
    m = loaded.bundle.manifest
    out = {}
    for modality, entry in (("visual", m.inputs.visual), ("tactile", m.inputs.tactile)):
        if entry.onnx_name not in arrays:
            raise BadTensor(f"input '{entry.onnx_name}' is missing; the model takes "
                            f"'{m.inputs.visual.onnx_name}' and '{m.inputs.tactile.onnx_name}'")
        arr = arrays[entry.onnx_name]
        want = [channels_of(m, modality), *entry.size]
        if arr.ndim != 4 or list(arr.shape[1:]) != want or arr.shape[0] < 1:
            raise BadTensor(f"input '{entry.onnx_name}' has shape {list(arr.shape)}; want [B, {want[0]}, "
                            f"{want[1]}, {want[2]}] (preprocessed as /model's manifest says)")
        if not np.isfinite(arr).all():
            raise BadTensor(f"input '{entry.onnx_name}' contains NaN or infinity")
        out[modality] = np.ascontiguousarray(arr, dtype=np.float32)
    if out["visual"].shape[0] != out["tactile"].shape[0]:
        raise BadTensor("inputs 'visual' and 'tactile' need the same batch size")
    if out["visual"].shape[0] > max_pairs:
        raise TooManyPairs(f"batch of {out['visual'].shape[0]} in one request; the limit is {max_pairs}")
    return out


def _parse_and_check(body: bytes | bytearray, header_length: str | None, loaded: Loaded, max_pairs: int
                     ) -> tuple[InferRequest, dict[str, np.ndarray]]:
    req, arrays = parse_infer_body(body, header_length)
    return req, check_inputs(loaded, arrays, max_pairs)


def encode_response(model: str, version: str, req: InferRequest, outputs: dict[str, np.ndarray]) -> Response:
    wanted = [o.name for o in req.outputs] if req.outputs else list(outputs)
    unknown = [n for n in wanted if n not in outputs]
    if unknown:
        raise BadTensor(f"unknown output {unknown[0]!r}; outputs are {sorted(outputs)}")
    binary_default = bool((req.parameters or {}).get("binary_data_output", False))
    flags = {o.name: bool((o.parameters or {}).get("binary_data", binary_default)) for o in req.outputs or []}
    head: dict[str, Any] = {"model_name": model, "model_version": version, "outputs": []}
    if req.id is not None:
        head["id"] = req.id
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
    return Response(header + b"".join(blobs), media_type="application/octet-stream",
                    headers={"Inference-Header-Content-Length": str(len(header))})


def router(state: AppState) -> APIRouter:
    r = APIRouter(prefix="/v2", tags=["kserve-v2"])

    def model_for(name: str) -> Loaded:
        loaded = state.require()
        if name != loaded.bundle.name:
            raise UnknownModel(f"no model named {name!r}; this server serves {loaded.bundle.name!r}")
        return loaded

    @r.get("")
    async def server_metadata() -> dict[str, Any]:
        return {"name": "vitapes", "version": "1", "extensions": ["binary_tensor_data"]}

    @r.get("/health/live")
    async def v2_live() -> dict[str, Any]:
        return {"live": True}

    @r.get("/health/ready", responses={503: ERROR_RESPONSES[503]})
    async def v2_ready() -> dict[str, Any]:
        state.require_ready()
        return {"ready": True}

    @r.get("/models/{name}", responses=ERROR_RESPONSES)
    async def model_metadata(name: str) -> dict[str, Any]:
        m = model_for(name).bundle.manifest
        inputs = [{"name": e.onnx_name, "datatype": "FP32", "shape": [-1, channels_of(m, modality), *e.size]}
                  for modality, e in (("visual", m.inputs.visual), ("tactile", m.inputs.tactile))]
        outputs = [{"name": m.outputs.embedding.onnx_name, "datatype": "FP32", "shape": [-1, m.outputs.embedding.dim]}]
        outputs += [{"name": h.onnx_name, "datatype": "FP32", "shape": [-1, len(h.labels)]} for h in m.outputs.heads]
        return {"name": m.name, "versions": [m.version], "platform": "onnxruntime_onnx",
                "inputs": inputs, "outputs": outputs}

    @r.get("/models/{name}/ready", responses=ERROR_RESPONSES)
    async def model_ready(name: str) -> dict[str, Any]:
        model_for(name)
        return {"name": name, "ready": True}

    @r.post("/models/{name}/infer", responses=ERROR_RESPONSES,
            openapi_extra={"requestBody": {"required": True, "content": {
                "application/json": {"schema": {"$ref": "#/components/schemas/InferRequest"}},
                "application/octet-stream": {"schema": {"type": "string", "format": "binary",
                                                        "description": "JSON header then binary tensors "
                                                        "(Inference-Header-Content-Length)"}}}}})
    async def infer(name: str, request: Request) -> Response:
        started = time.monotonic()
        loaded = model_for(name)
        body = await read_body(request)
        req, tensors = await run_sized(len(body), _parse_and_check, body, request.headers.get(BINARY_HEADER),
                                       loaded, state.settings.max_pairs_per_request)
        deadline = started + request_timeout_s(request, state.settings)
        result = await submit(request, loaded.batcher, tensors, deadline - time.monotonic())
        state.metrics.observe_served("/v2/infer", len(tensors["visual"]), (time.monotonic() - started) * 1000)
        return encode_response(name, loaded.bundle.manifest.version, req, result.outputs)

    return r
