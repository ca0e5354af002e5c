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

import contextlib
import json
import logging
import time
from dataclasses import dataclass
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from service import errors
from service.api.auth import accepted_keys, check_authorization
from service.api.offload import run_sized
from service.api.parsing import stream_frame
from service.serving.app_state import AppState
from service.serving.caller import lane_of, timeout_s
from service.serving.endpoint import Call, ModelRef
from service.serving.endpoints.predict import FramePredict
from service.serving.request_path import RequestPath
from service.serving.stream import Answers, Charge, FrameLog, FrameStream, frame_caller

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


def frame_answers(
    state: AppState, path: RequestPath, deadline_s: float, priority: str, model: ModelRef
) -> Answers[Message, dict[str, Any]]:
    """A stream's frames through /predict's steps, each within `deadline_s` of its arrival."""
    settings, endpoint = state.settings, FramePredict()

    async def compute(message: Message) -> dict[str, Any]:
        async def read() -> Any:
            return await run_sized(len(message.data), stream_frame, message.data, settings)

        with state.in_flight():  # a drain waits for frames being computed
            answer: dict[str, Any] = await path.run(
                endpoint, Call(frame_caller(deadline_s, message.received, priority), read, model)
            )
        return answer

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
        query = ws.query_params
        try:
            priority = lane_of(query.get("priority"), "query.priority")
            deadline_s = timeout_s(query.get("timeout_ms"), settings.request_timeout_ms, "query.timeout_ms")
            if settings.api_key_scope == "all":
                check_authorization(ws.headers.get("authorization"), keys)
        except errors.DomainError as exc:
            await ws.close(POLICY_VIOLATION, exc.message[:120])  # before accept: answered 403
            return
        await ws.accept()
        frames: FrameStream[Message, dict[str, Any]] = FrameStream(
            frame_answers(state, path, deadline_s, priority, ModelRef(query.get("model"), query.get("version"))),
            ws.send_json,
            settings.stream_window,
            Charge(state.budget, _message_size) if state.budget is not None else None,
            log=FrameLog("WS", "/stream", _message_size),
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
