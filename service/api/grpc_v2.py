"""KServe v2 over gRPC (the Open Inference Protocol's GRPCInferenceService), so `tritonclient.grpc`
and other v2 clients work: health, metadata and ModelInfer on the model's preprocessed FP32 inputs,
typed (`contents.fp32_contents`) or raw (`raw_input_contents`). The RPCs are a few lines over the
KServe v2 data plane that HTTP uses too (service/serving/endpoints/v2.py); this module turns the
protobuf messages into its requests and its answers back. A project error answers the gRPC status
service/errors.py's table gives it (INVALID_ARGUMENT for a client's mistake, RESOURCE_EXHAUSTED
for a limit, UNAVAILABLE for an overload, DEADLINE_EXCEEDED), with the same message as HTTP's.

The server runs on the app's event loop, started and stopped by its lifespan, on
VITAPES_GRPC_PORT (0: none).
"""

from __future__ import annotations

import asyncio
import functools
import logging
import time
from collections.abc import AsyncIterator
from typing import Any

import grpc
import numpy as np

from service import errors
from service.api.auth import accepted_keys, check_authorization
from service.api.kserve import ITEM_BYTES, NUMPY
from service.api.offload import run_sized
from service.api.proto import kserve_v2_pb2 as pb
from service.serving import request_context
from service.serving.access_log import Exchange, log_access
from service.serving.app_state import AppState
from service.serving.caller import Caller
from service.serving.endpoint import Call, ModelRef
from service.serving.endpoints.v2 import SERVER, DataPlane, Infer, RequestedOutput, V2Answer, V2Request
from service.serving.endpoints.v2_inputs import InputTensor, check_count, split_bytes
from service.serving.request_context import REQUEST_ID_HEADER, request_id_from
from service.serving.request_path import RequestPath
from service.serving.stream import Answers, Charge, FrameLog, FrameStream, frame_caller

logger = logging.getLogger(__name__)

SERVICE = "inference.GRPCInferenceService"


def status_of(exc: errors.DomainError) -> grpc.StatusCode:
    return grpc.StatusCode[errors.answer_of(exc).grpc]


class InferenceService:
    """The six RPCs (RPCS names them), each (request message, call context) -> answer message."""

    def __init__(self, state: AppState, path: RequestPath) -> None:
        self.state, self.path = state, path
        self.plane, self.infer = DataPlane(state), Infer(state, "grpc ModelInfer")
        self.keys = accepted_keys(state.settings)

    async def server_live(self, _request: Any, _context: grpc.aio.ServicerContext) -> Any:
        return pb.ServerLiveResponse(live=True)

    async def server_ready(self, _request: Any, _context: grpc.aio.ServicerContext) -> Any:
        return pb.ServerReadyResponse(ready=self.plane.server_ready())

    async def model_ready(self, request: Any, _context: grpc.aio.ServicerContext) -> Any:
        self.plane.model_ready(request.name, request.version)
        return pb.ModelReadyResponse(ready=True)

    async def server_metadata(self, _request: Any, context: grpc.aio.ServicerContext) -> Any:
        self._check_key(context)
        return pb.ServerMetadataResponse(**SERVER, extensions=[])

    async def model_metadata(self, request: Any, context: grpc.aio.ServicerContext) -> Any:
        self._check_key(context)
        meta = self.plane.model_metadata(request.name, request.version)
        tensor = pb.ModelMetadataResponse.TensorMetadata
        return pb.ModelMetadataResponse(
            **{k: meta[k] for k in ("name", "versions", "platform")},
            inputs=[tensor(**t) for t in meta["inputs"]],
            outputs=[tensor(**t) for t in meta["outputs"]],
        )

    async def model_infer(self, request: Any, context: grpc.aio.ServicerContext) -> Any:
        self._check_key(context)
        with self.state.in_flight():  # the drain waits for these as for HTTP requests
            return encode_response(await self.path.run(self.infer, self._call(request, self._caller(context))))

    def _call(self, request: Any, caller: Caller) -> Call[V2Request]:
        async def read() -> V2Request:
            return v2_request(request)  # the message arrived parsed

        return Call(caller, read, ModelRef(request.model_name or None, request.model_version or None))

    async def model_stream_infer(self, requests: AsyncIterator[Any], context: grpc.aio.ServicerContext) -> Any:
        """Triton's bidirectional stream: one answer per request, in order, the newest kept under
        backpressure (service/serving/stream.py)."""
        self._check_key(context)
        out: asyncio.Queue[Any] = asyncio.Queue(maxsize=1)  # answers wait for the client to read them
        window, budget = self.state.settings.stream_window, self.state.budget
        charge = Charge(budget, _request_size) if budget is not None else None
        log = FrameLog("GRPC", "ModelStreamInfer", _request_size)
        frames: FrameStream[Any, Any] = FrameStream(self._stream_answers(context), out.put, window, charge, log=log)
        reader = asyncio.create_task(self._feed(requests, frames, out))
        try:
            while (answer := await out.get()) is not _END:
                yield answer
        finally:
            reader.cancel()
            await frames.cancel()  # a client gone mid-stream: its queued frames leave the batcher

    @staticmethod
    async def _feed(requests: AsyncIterator[Any], frames: FrameStream[Any, Any], out: asyncio.Queue[Any]) -> None:
        """The client's requests into the stream; after its half-close, the last answers, then the end."""
        try:
            async for request in requests:
                frames.put((request, time.monotonic()))
                await frames.room()  # a client that does not read its answers is not read either
            await frames.close()
        finally:
            task = asyncio.current_task()
            if task is None or not task.cancelling():  # cancelled: the handler has stopped waiting
                await out.put(_END)

    def _stream_answers(self, context: grpc.aio.ServicerContext) -> Answers[Any, Any]:
        timeout_s = self._caller(context).timeout_s

        async def compute(frame: Any) -> Any:
            request, received = frame
            with self.state.in_flight():
                answer = await self.path.run(self.infer, self._call(request, frame_caller(timeout_s, received)))
            return pb.ModelStreamInferResponse(infer_response=encode_response(answer))

        def dropped(frame: Any, reason: str) -> Any:
            request = frame[0]
            response = pb.ModelInferResponse(model_name=request.model_name, id=request.id)
            response.parameters["dropped"].bool_param = True
            response.parameters["reason"].string_param = reason
            return pb.ModelStreamInferResponse(infer_response=response)

        def failed(frame: Any, exc: errors.DomainError) -> Any:
            request = frame[0]
            response = pb.ModelInferResponse(model_name=request.model_name, id=request.id)
            return pb.ModelStreamInferResponse(error_message=f"{exc.code}: {exc.message}", infer_response=response)

        return Answers(compute, dropped, failed)

    async def health_check(self, request: Any, _context: grpc.aio.ServicerContext) -> Any:
        """grpc.health.v1: SERVING when ready (the whole server, service "", or the v2 service)."""
        status = pb.HealthCheckResponse.ServingStatus
        if request.service not in ("", SERVICE):
            return pb.HealthCheckResponse(status=status.SERVICE_UNKNOWN)
        try:
            self.state.require_ready()
        except errors.NotReady:
            return pb.HealthCheckResponse(status=status.NOT_SERVING)
        return pb.HealthCheckResponse(status=status.SERVING)

    def _caller(self, context: grpc.aio.ServicerContext) -> Caller:
        """The call's deadline (the client's, within the server's request timeout). A client that
        cancels cancels this handler's task, which withdraws its work: nothing else to watch."""
        timeout = self.state.settings.request_timeout_ms / 1000
        remaining = context.time_remaining()
        if remaining is not None:
            timeout = min(timeout, max(0.0, remaining))
        return Caller(timeout)

    def _check_key(self, context: grpc.aio.ServicerContext) -> None:
        """VITAPES_API_KEY_SCOPE=all: `authorization: Bearer <key>` metadata, as HTTP's header."""
        if self.state.settings.api_key_scope != "all":
            return
        metadata = {k.lower(): v for k, v in context.invocation_metadata() or ()}
        check_authorization(str(metadata.get("authorization", "")), self.keys)


_END = object()  # after a stream's last answer


def _request_size(frame: tuple[Any, float]) -> int:
    return int(frame[0].ByteSize())


def parameters(params: Any) -> dict[str, Any]:
    """A v2 `parameters` map -> plain values."""
    return {
        k: getattr(v, v.WhichOneof("parameter_choice")) for k, v in params.items() if v.WhichOneof("parameter_choice")
    }


def input_tensors(request: Any) -> list[InputTensor]:
    """Each input and where its values are: `raw_input_contents` (little-endian bytes, one entry per
    input; BYTES serialised with 4-byte lengths) or the typed `contents`. Counts are checked here,
    values are read later (after admission, off the event loop)."""
    raw = list(request.raw_input_contents)
    if raw and len(raw) != len(request.inputs):
        raise errors.BadTensor(
            f"raw_input_contents has {len(raw)} entries for {len(request.inputs)} inputs; give one per input"
        )
    out = []
    for i, t in enumerate(request.inputs):
        if t.datatype not in TYPED:
            raise errors.BadTensor(f"input '{t.name}' has datatype {t.datatype}; accepted are FP32, UINT8 and BYTES")
        shape = tuple(int(d) for d in t.shape)
        data = raw[i] if raw else None
        if t.datatype != "BYTES":
            given = (
                len(data) // ITEM_BYTES[t.datatype] if data is not None else len(getattr(t.contents, TYPED[t.datatype]))
            )
            where = "raw_input_contents" if data is not None else f"contents.{TYPED[t.datatype]}"
            if data is not None and len(data) % ITEM_BYTES[t.datatype]:
                raise errors.BadTensor(f"input '{t.name}': {where} is not a whole number of values")
            check_count(t.name, shape, given, where)
        out.append(InputTensor(t.name, t.datatype, shape, functools.partial(_values, t, shape, data)))
    return out


def _values(t: Any, shape: tuple[int, ...], data: bytes | None) -> Any:
    if t.datatype == "BYTES":
        return split_bytes(data, t.name) if data is not None else list(t.contents.bytes_contents)
    if data is not None:
        return np.frombuffer(data, dtype=NUMPY[t.datatype]).reshape(shape)
    values = np.asarray(getattr(t.contents, TYPED[t.datatype]), dtype=np.float32 if t.datatype == "FP32" else np.int64)
    if t.datatype == "UINT8" and values.size and values.max() > 255:
        raise errors.BadTensor(f"input '{t.name}': UINT8 values are 0 to 255")
    return values.astype(NUMPY[t.datatype]).reshape(shape)


def v2_request(request: Any) -> V2Request:
    """A ModelInferRequest -> the data plane's request (values read later, off the event loop)."""
    outputs = [RequestedOutput(o.name) for o in request.outputs]
    offload = functools.partial(run_sized, request.ByteSize())
    return V2Request(request.id or None, input_tensors(request), parameters(request.parameters), outputs, offload)


def encode_response(answer: V2Answer) -> Any:
    """Raw little-endian FP32 outputs in `raw_output_contents`, in the order of `outputs`, as Triton answers."""
    response = pb.ModelInferResponse(
        model_name=answer.model_name, model_version=answer.model_version, id=answer.request.id or ""
    )
    for name, values in answer.outputs.items():
        arr = np.ascontiguousarray(values, dtype="<f4")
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
HEALTH = "grpc.health.v1.Health"
TYPED = {"FP32": "fp32_contents", "UINT8": "uint_contents", "BYTES": "bytes_contents"}  # typed contents' field


def _unary(service: InferenceService, name: str) -> grpc.RpcMethodHandler:
    method = getattr(service, RPCS[name])

    async def handle(request: Any, context: grpc.aio.ServicerContext) -> Any:
        # As an HTTP request: an id (the client's `x-request-id` metadata when valid) in the call's
        # log lines, and one access-log line with the status HTTP would have answered.
        given = {k.lower(): v for k, v in context.invocation_metadata() or ()}.get(REQUEST_ID_HEADER)
        context_, token = request_context.begin(request_id_from(given.encode() if isinstance(given, str) else None))
        exchange, started = Exchange(status=200, bytes_in=request.ByteSize()), time.monotonic()
        try:
            return await method(request, context)
        except errors.DomainError as exc:
            exchange.status = errors.answer_of(exc).http
            await context.abort(status_of(exc), exc.message)
        except asyncio.CancelledError:
            exchange.status = 499  # the client left (nginx's code): nobody reads the answer
            raise
        except Exception:  # noqa: BLE001 - a client never sees a stack trace; the log has it
            exchange.status = errors.INTERNAL.http
            logger.exception("grpc %s failed", name)
            await context.abort(grpc.StatusCode.INTERNAL, errors.Internal().message)
        finally:
            log_access("GRPC", name, exchange, context_, started)
            request_context.end(token)

    request_type, response_type = getattr(pb, name + "Request"), getattr(pb, name + "Response")
    return grpc.unary_unary_rpc_method_handler(
        handle, request_deserializer=request_type.FromString, response_serializer=response_type.SerializeToString
    )


def _stream(service: InferenceService) -> grpc.RpcMethodHandler:
    async def handle(requests: AsyncIterator[Any], context: grpc.aio.ServicerContext) -> AsyncIterator[Any]:
        try:
            async for answer in service.model_stream_infer(requests, context):
                yield answer
        except errors.DomainError as exc:  # of the stream itself (its key); a frame's go in its answer
            await context.abort(status_of(exc), exc.message)
        except Exception:  # noqa: BLE001 - a client never sees a stack trace; the log has it
            logger.exception("grpc ModelStreamInfer failed")
            await context.abort(grpc.StatusCode.INTERNAL, errors.Internal().message)

    return grpc.stream_stream_rpc_method_handler(
        handle,
        request_deserializer=pb.ModelInferRequest.FromString,
        response_serializer=pb.ModelStreamInferResponse.SerializeToString,
    )


def _health(service: InferenceService) -> grpc.RpcMethodHandler:
    return grpc.unary_unary_rpc_method_handler(
        service.health_check,
        request_deserializer=pb.HealthCheckRequest.FromString,
        response_serializer=pb.HealthCheckResponse.SerializeToString,
    )


async def start_server(state: AppState, path: RequestPath) -> grpc.aio.Server | None:
    """The gRPC server on VITAPES_GRPC_PORT, serving; None when the port is 0."""
    settings = state.settings
    if not settings.grpc_port:
        return None
    service = InferenceService(state, path)
    # The HTTP body's limit, or twice the largest legal request of preprocessed tensors if that is
    # more, so a request a few pairs over the limit is told the limit (RESOURCE_EXHAUSTED,
    # too_many_pairs); far larger ones are refused by gRPC itself, also RESOURCE_EXHAUSTED, before
    # they are read whole.
    pair_bytes = sum(4 * int(np.prod(t.shape)) for t in state.require().bundle.signature.inputs.values())
    limit = max(settings.max_body_bytes, 2 * settings.max_pairs_per_request * pair_bytes + (1 << 20))
    handlers = {name: _unary(service, name) for name in RPCS}
    handlers["ModelStreamInfer"] = _stream(service)
    server = grpc.aio.server(
        options=[
            ("grpc.max_receive_message_length", limit),
            ("grpc.max_send_message_length", limit),
            # gRPC's default SO_REUSEPORT would let a second server bind the same port and take a
            # share of the calls unseen; a port in use must stop the start instead, as HTTP's does.
            ("grpc.so_reuseport", 0),
        ]
    )
    server.add_generic_rpc_handlers(
        (
            grpc.method_handlers_generic_handler(SERVICE, handlers),
            grpc.method_handlers_generic_handler(HEALTH, {"Check": _health(service)}),
        )
    )
    host = f"[{settings.host}]" if ":" in settings.host else settings.host  # an IPv6 address
    address = f"{host}:{settings.grpc_port}"
    try:
        server.add_insecure_port(address)
    except RuntimeError as exc:
        raise RuntimeError(f"cannot listen for gRPC on {address} (VITAPES_GRPC_PORT): {exc}") from exc
    await server.start()
    logger.info("gRPC (KServe v2) listening on %s", address)
    return server
