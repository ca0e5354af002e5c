"""WebSocket /stream: a robot's (or a browser's, or a ROS bridge's) frames over one connection.

Each text message is a /predict JSON body with an `id` (and optionally `priority`); each answer is
the /predict answer with that `id`, in the order the frames came. Backpressure keeps the newest
frame (service/serving/stream.py): a frame that cannot be computed in time is answered
`{"id": ..., "dropped": true, "reason": ...}`. A frame with an error is answered
`{"id": ..., "error": {"code", "message"}}` and the stream goes on.

Query parameters set the stream's defaults: `priority` (realtime: the batcher's lane for a control
loop), `timeout_ms` (each frame's deadline from its arrival, at most VITAPES_REQUEST_TIMEOUT_MS),
and `model` / `version` (a message's own `model` and `version` win).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import logging
import time
from dataclasses import dataclass
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from fastapi.exceptions import RequestValidationError
from fastapi.security import HTTPAuthorizationCredentials

from service import errors
from service.api.auth import accepted_keys, check_key
from service.api.http_errors import validation_message
from service.api.inference import predict_steps
from service.api.offload import run_sized
from service.api.parsing import json_pairs
from service.api.schemas import StreamFrame
from service.serving.dispatch import Caller, priority_of, timeout_s
from service.serving.request_path import ModelRef, RequestPath
from service.serving.state import AppState
from service.serving.stream import Answers, Charge, FrameStream

logger = logging.getLogger(__name__)

POLICY_VIOLATION = 1008  # WebSocket close codes (RFC 6455)
TRY_AGAIN_LATER = 1013


@dataclass(frozen=True)
class Message:
    data: bytes
    received: float  # time.monotonic()


def message_id(data: bytes) -> Any:
    """The `id` of a message that did not validate, if one can be read at all."""
    with contextlib.suppress(ValueError, AttributeError, TypeError):
        return json.loads(data).get("id")
    return None


async def _never() -> None:
    await asyncio.Event().wait()


def frame_answers(
    state: AppState, path: RequestPath, deadline_s: float, priority: str, model: ModelRef = (None, None)
) -> Answers[Message, dict[str, Any]]:
    """A stream's frames through /predict's steps, each within `deadline_s` of its arrival."""
    settings = state.settings

    async def compute(message: Message) -> dict[str, Any]:
        async def read() -> Any:
            size, limit = len(message.data), settings.max_pairs_per_request
            return await run_sized(size, json_pairs, message.data, StreamFrame, "pairs", settings, limit)

        steps = predict_steps(read, model)
        answer = steps.answer
        # The answer is /predict's with the frame's id (the parsed request's, StreamFrame.id).
        steps = dataclasses.replace(steps, answer=lambda *args: {"id": args[1][1].id, **answer(*args)})
        waited = time.monotonic() - message.received  # in the stream's waiting slot
        caller = Caller(max(0.0, deadline_s - waited), _never, priority)
        state.requests_in_flight += 1  # a drain waits for frames being computed
        try:
            result: dict[str, Any] = await path.run(caller, steps)
        except RequestValidationError as exc:
            raise errors.InvalidRequest(validation_message(exc)) from None
        finally:
            state.requests_in_flight -= 1
        return result

    def dropped(message: Message, reason: str) -> dict[str, Any]:
        return {"id": message_id(message.data), "dropped": True, "reason": reason}

    def failed(message: Message, exc: errors.DomainError) -> dict[str, Any]:
        return {"id": message_id(message.data), "error": {"code": exc.code, "message": exc.message}}

    return Answers(compute, dropped, failed)


def router(state: AppState, path: RequestPath) -> APIRouter:
    r = APIRouter()
    settings = state.settings
    keys = accepted_keys(settings)

    @r.websocket("/stream")
    async def stream(ws: WebSocket) -> None:
        try:
            priority = priority_of(ws.query_params.get("priority"), ("query", "priority"))
            deadline_s = timeout_s(
                ws.query_params.get("timeout_ms"), settings.request_timeout_ms, ("query", "timeout_ms")
            )
            if settings.api_key_scope == "all":
                _check_key(ws, keys)
        except (RequestValidationError, errors.DomainError) as exc:
            reason = validation_message(exc) if isinstance(exc, RequestValidationError) else exc.message
            await ws.close(POLICY_VIOLATION, reason[:120])  # before accept: answered 403
            return
        await ws.accept()
        frames: FrameStream[Message, dict[str, Any]] = FrameStream(
            frame_answers(
                state, path, deadline_s, priority, (ws.query_params.get("model"), ws.query_params.get("version"))
            ),
            ws.send_json,
            settings.stream_window,
            Charge(state.budget, _message_size) if state.budget is not None else None,
        )
        await _receive(ws, frames, state)

    return r


async def _receive(ws: WebSocket, frames: FrameStream[Message, dict[str, Any]], state: AppState) -> None:
    """Feed the stream until the client closes (its queued frames are withdrawn) or a drain begins
    (the frames received are answered, then the socket is closed: reconnect elsewhere)."""
    try:
        while True:
            await frames.room()  # a client that does not read its answers is not read either
            message = await ws.receive()
            if message["type"] == "websocket.disconnect":
                raise WebSocketDisconnect(message.get("code", 1000))
            if state.draining:
                await frames.close()
                await ws.close(TRY_AGAIN_LATER, "the service is draining; reconnect to another replica")
                return
            data = message.get("bytes") or (message.get("text") or "").encode()
            frames.put(Message(data, time.monotonic()))
    except WebSocketDisconnect:
        await frames.cancel()  # the client is gone: its queued frames leave the batcher
    except BaseException:
        await frames.cancel()
        raise


def _message_size(message: Message) -> int:
    return len(message.data)


def _check_key(ws: WebSocket, keys: list[bytes]) -> None:
    scheme, _, token = ws.headers.get("authorization", "").partition(" ")
    bearer = scheme.lower() == "bearer" and token
    check_key(HTTPAuthorizationCredentials(scheme=scheme, credentials=token) if bearer else None, keys)
