"""KServe v2 over gRPC (the Open Inference Protocol's GRPCInferenceService), so `tritonclient.grpc`
and other v2 clients work: health, metadata and ModelInfer on the model's preprocessed FP32 inputs,
typed (`contents.fp32_contents`) or raw (`raw_input_contents`). Inference takes the HTTP path's
admission, deadline and batcher (service/serving/request_path.py); a domain error answers the
status code HTTP's would (INVALID_ARGUMENT for 400/422, RESOURCE_EXHAUSTED for 413,
UNAVAILABLE for 503, DEADLINE_EXCEEDED for 504), with the same message.

The server runs on the app's event loop, started and stopped by its lifespan, on
VITAPES_GRPC_PORT (0: none).
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Awaitable, Callable
from typing import Any

import grpc
import numpy as np
from fastapi.security import HTTPAuthorizationCredentials

from service import errors
from service.api.auth import accepted_keys, check_key
from service.api.http_errors import STATUS
from service.api.kserve import PLATFORMS
from service.api.offload import run_sized
from service.api.proto import kserve_v2_pb2 as pb
from service.serving.dispatch import Caller
from service.serving.request_path import RequestPath, Work
from service.serving.state import AppState, Loaded

logger = logging.getLogger(__name__)

SERVICE = "inference.GRPCInferenceService"
CODES = {
    400: grpc.StatusCode.INVALID_ARGUMENT,
    401: grpc.StatusCode.UNAUTHENTICATED,
    403: grpc.StatusCode.PERMISSION_DENIED,
    404: grpc.StatusCode.NOT_FOUND,
    408: grpc.StatusCode.DEADLINE_EXCEEDED,
    409: grpc.StatusCode.ALREADY_EXISTS,
    413: grpc.StatusCode.RESOURCE_EXHAUSTED,
    415: grpc.StatusCode.INVALID_ARGUMENT,
    422: grpc.StatusCode.INVALID_ARGUMENT,
    503: grpc.StatusCode.UNAVAILABLE,
    504: grpc.StatusCode.DEADLINE_EXCEEDED,
    507: grpc.StatusCode.RESOURCE_EXHAUSTED,
}


def status_of(exc: errors.DomainError) -> grpc.StatusCode:
    http = next((s for cls, s in STATUS.items() if isinstance(exc, cls)), 500)
    return CODES.get(http, grpc.StatusCode.INTERNAL)


class InferenceService:
    """The six RPCs (RPCS names them), each (request message, call context) -> answer message."""

    def __init__(self, state: AppState, path: RequestPath) -> None:
        self.state, self.path = state, path
        self.keys = accepted_keys(state.settings)

    async def server_live(self, _request: Any, _context: grpc.aio.ServicerContext) -> Any:
        return pb.ServerLiveResponse(live=True)

    async def server_ready(self, _request: Any, _context: grpc.aio.ServicerContext) -> Any:
        try:
            self.state.require_ready()
        except errors.NotReady:
            return pb.ServerReadyResponse(ready=False)
        return pb.ServerReadyResponse(ready=True)

    async def model_ready(self, request: Any, _context: grpc.aio.ServicerContext) -> Any:
        self._model(request.name, request.version)
        return pb.ModelReadyResponse(ready=True)

    async def server_metadata(self, _request: Any, context: grpc.aio.ServicerContext) -> Any:
        self._check_key(context)
        return pb.ServerMetadataResponse(name="vitapes", version="1", extensions=[])

    async def model_metadata(self, request: Any, context: grpc.aio.ServicerContext) -> Any:
        self._check_key(context)
        loaded = self._model(request.name, request.version)
        signature, manifest = loaded.bundle.signature, loaded.bundle.manifest
        tensor = pb.ModelMetadataResponse.TensorMetadata
        return pb.ModelMetadataResponse(
            name=manifest.name,
            versions=[manifest.version],
            platform=PLATFORMS.get(loaded.choice.runtime, loaded.choice.runtime),
            inputs=[tensor(name=t.name, datatype="FP32", shape=[-1, *t.shape]) for t in signature.inputs.values()],
            outputs=[tensor(name=t.name, datatype="FP32", shape=[-1, *t.shape]) for t in signature.outputs],
        )

    async def model_infer(self, request: Any, context: grpc.aio.ServicerContext) -> Any:
        self._check_key(context)
        loaded, started = self.path.admit()
        self._model(request.model_name, request.model_version)
        count, decode = plan_inputs(loaded, request, self.state.settings.max_pairs_per_request)
        wanted = requested_outputs(loaded, request)
        size = request.ByteSize()
        work = Work(count, lambda start, stop: _rows(run_sized(size, decode), start, stop))
        self.state.requests_in_flight += 1  # the drain waits for these as for HTTP requests
        try:
            done = await self.path.compute(self._caller(context), loaded, work, started)
        finally:
            self.state.requests_in_flight -= 1
        self.path.served("grpc ModelInfer", done)
        return encode_response(loaded, request, wanted, done.outputs)

    def _model(self, name: str, version: str) -> Loaded:
        loaded = self.state.require()
        manifest = loaded.bundle.manifest
        if name != manifest.name:
            raise errors.UnknownModel(f"no model named {name!r}; this server serves {manifest.name!r}")
        if version and version != manifest.version:
            raise errors.UnknownModel(f"{name} has no version {version!r}; it serves {manifest.version!r}")
        return loaded

    def _caller(self, context: grpc.aio.ServicerContext) -> Caller:
        """The call's deadline (the client's, within the server's request timeout). A client that
        cancels cancels this handler's task, which withdraws its work: nothing else to watch."""
        timeout = self.state.settings.request_timeout_ms / 1000
        remaining = context.time_remaining()
        if remaining is not None:
            timeout = min(timeout, max(0.0, remaining))
        return Caller(timeout, _never)

    def _check_key(self, context: grpc.aio.ServicerContext) -> None:
        """VITAPES_API_KEY_SCOPE=all: `authorization: Bearer <key>` metadata, as HTTP's header."""
        if self.state.settings.api_key_scope != "all":
            return
        metadata = {k.lower(): v for k, v in context.invocation_metadata() or ()}
        scheme, _, token = str(metadata.get("authorization", "")).partition(" ")
        bearer = scheme.lower() == "bearer" and token
        check_key(HTTPAuthorizationCredentials(scheme=scheme, credentials=token) if bearer else None, self.keys)


async def _never() -> None:
    await asyncio.Event().wait()


async def _rows(arrays: Awaitable[dict[str, np.ndarray]], start: int, stop: int) -> dict[str, np.ndarray]:
    return {k: v[start:stop] for k, v in (await arrays).items()}


def _check_tensor(t: Any, want: list[int], raw: bytes | None) -> None:
    """One input's shape against the model's [B, C, H, W], and its values' count against the shape."""
    shape = list(t.shape)
    if len(shape) != 4 or shape[1:] != want or shape[0] < 1:
        raise errors.BadTensor(
            f"input '{t.name}' has shape {shape}; want [B, {want[0]}, {want[1]}, {want[2]}] "
            "(preprocessed as /model's manifest says)"
        )
    values = int(np.prod(shape))
    given = len(raw) / 4 if raw is not None else len(t.contents.fp32_contents)
    if given != values:
        where = "raw_input_contents" if raw is not None else "contents.fp32_contents"
        raise errors.BadTensor(f"input '{t.name}': {where} holds {given:g} values; shape {shape} needs {values}")


def plan_inputs(loaded: Loaded, request: Any, max_pairs: int) -> tuple[int, Callable[[], dict[str, np.ndarray]]]:
    """Check names, datatypes, shapes and sizes against the model without reading values -> the
    batch size and a function that reads the values (off the event loop)."""
    signature = loaded.bundle.signature
    by_name = {t.name: (i, t) for i, t in enumerate(request.inputs)}
    raw = list(request.raw_input_contents)
    if raw and len(raw) != len(request.inputs):
        raise errors.BadTensor(
            f"raw_input_contents has {len(raw)} entries for {len(request.inputs)} inputs; give one per input"
        )
    for t in request.inputs:
        if t.datatype != "FP32":
            raise errors.BadTensor(f"input '{t.name}' has datatype {t.datatype}; only FP32 is accepted")
    batch, sources = set(), {}
    for modality, entry in signature.inputs.items():
        if entry.name not in by_name:
            names = " and ".join(f"'{n}'" for n in signature.input_names.values())
            raise errors.BadTensor(f"input '{entry.name}' is missing; the model takes {names}")
        index, t = by_name[entry.name]
        data = raw[index] if raw else None
        _check_tensor(t, list(entry.shape), data)
        batch.add(t.shape[0])
        sources[modality] = (t, data)
    if len(batch) != 1:
        raise errors.BadTensor("inputs 'visual' and 'tactile' need the same batch size")
    count = batch.pop()
    if count > max_pairs:
        raise errors.TooManyPairs(f"batch of {count} in one request; the limit is {max_pairs}")

    def decode() -> dict[str, np.ndarray]:
        out = {}
        for modality, (t, data) in sources.items():
            if data is not None:
                arr = np.frombuffer(data, dtype="<f4").reshape(list(t.shape))
            else:
                arr = np.asarray(t.contents.fp32_contents, dtype=np.float32).reshape(list(t.shape))
            if not np.isfinite(arr).all():
                raise errors.BadTensor(f"input '{t.name}' contains NaN or infinity")
            out[modality] = np.ascontiguousarray(arr, dtype=np.float32)
        return out

    return count, decode


def requested_outputs(loaded: Loaded, request: Any) -> list[str]:
    """The outputs asked for (all, in the model's order, if none), checked before computing."""
    names = loaded.bundle.signature.output_names
    wanted = [o.name for o in request.outputs] or list(names)
    unknown = [n for n in wanted if n not in names]
    if unknown:
        raise errors.BadTensor(f"unknown output {unknown[0]!r}; outputs are {sorted(names)}")
    return wanted


def encode_response(loaded: Loaded, request: Any, wanted: list[str], outputs: dict[str, np.ndarray]) -> Any:
    """Raw little-endian FP32 outputs in `raw_output_contents`, in the order of `outputs`, as Triton answers."""
    manifest = loaded.bundle.manifest
    response = pb.ModelInferResponse(model_name=manifest.name, model_version=manifest.version, id=request.id)
    for name in wanted:
        arr = np.ascontiguousarray(outputs[name], dtype="<f4")
        response.outputs.add(name=name, datatype="FP32", shape=list(arr.shape))
        response.raw_output_contents.append(arr.tobytes())
    return response


RPCS = {  # the protocol's method name -> InferenceService's
    "ServerLive": "server_live",
    "ServerReady": "server_ready",
    "ModelReady": "model_ready",
    "ServerMetadata": "server_metadata",
    "ModelMetadata": "model_metadata",
    "ModelInfer": "model_infer",
}


def _unary(service: InferenceService, name: str) -> grpc.RpcMethodHandler:
    method = getattr(service, RPCS[name])

    async def handle(request: Any, context: grpc.aio.ServicerContext) -> Any:
        try:
            return await method(request, context)
        except errors.DomainError as exc:
            await context.abort(status_of(exc), exc.message)
        except Exception:  # noqa: BLE001 - a client never sees a stack trace; the log has it
            logger.exception("grpc %s failed", name)
            await context.abort(grpc.StatusCode.INTERNAL, "the server failed on this request; see its log")

    request_type, response_type = getattr(pb, name + "Request"), getattr(pb, name + "Response")
    return grpc.unary_unary_rpc_method_handler(
        handle, request_deserializer=request_type.FromString, response_serializer=response_type.SerializeToString
    )


async def start_server(state: AppState, path: RequestPath) -> grpc.aio.Server | None:
    """The gRPC server on VITAPES_GRPC_PORT, serving; None when the port is 0."""
    settings = state.settings
    if not settings.grpc_port:
        return None
    service = InferenceService(state, path)
    # Twice the largest legal request (preprocessed pairs are 1.2 MB each at 224 px), so a request a
    # few pairs over the limit is told the limit (RESOURCE_EXHAUSTED, too_many_pairs); far larger
    # ones are refused by gRPC itself, also RESOURCE_EXHAUSTED, before they are read whole.
    pair_bytes = sum(4 * int(np.prod(t.shape)) for t in state.require().bundle.signature.inputs.values())
    limit = 2 * settings.max_pairs_per_request * pair_bytes + (1 << 20)
    handlers = {name: _unary(service, name) for name in RPCS}
    server = grpc.aio.server(
        options=[
            ("grpc.max_receive_message_length", limit),
            ("grpc.max_send_message_length", limit),
            # gRPC's default SO_REUSEPORT would let a second server bind the same port and take a
            # share of the calls unseen; a port in use must stop the start instead, as HTTP's does.
            ("grpc.so_reuseport", 0),
        ]
    )
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(SERVICE, handlers),))
    host = f"[{settings.host}]" if ":" in settings.host else settings.host  # an IPv6 address
    address = f"{host}:{settings.grpc_port}"
    try:
        server.add_insecure_port(address)
    except RuntimeError as exc:
        raise RuntimeError(f"cannot listen for gRPC on {address} (VITAPES_GRPC_PORT): {exc}") from exc
    await server.start()
    logger.info("gRPC (KServe v2) listening on %s", address)
    return server
