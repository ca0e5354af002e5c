"""Pure ASGI middleware (no BaseHTTPMiddleware, so client disconnects still reach the routes).

Before a body is read: the body limit (413) and the memory budget (503 `server_busy` with
Retry-After), both from Content-Length; a body without a length is charged as it streams. While it
is read: the body limit again, and the body-read timeout (408 `request_timeout`). After: responses
are counted by route and status.

An answer sent before the request's body was read (a refusal at admission, a full queue, a limit)
lingers, as nginx's lingering_close does: its last chunk waits until the rest of the body has been
read and discarded (at most the body limit, within LINGER_S and LINGER_IDLE_S between chunks). A
client that writes its whole body before it reads (Python's urllib, requests) would otherwise see
the connection reset, since a socket closed with unread data answers the peer's writes with a
reset, and never read the answer.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

from service.api.http_errors import error_body
from service.errors import PayloadTooLarge, RequestTimeout, ServerBusy
from service.serving import request_context
from service.serving.admission import BODY_MEMORY_FACTOR, MemoryBudget
from service.serving.metrics import Metrics
from service.serving.request_context import REQUEST_ID_HEADER, RequestContext, request_id_from
from service.serving.state import AppState

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

# One access-log line per request. Answered requests log as "vitapes.access", which the server's
# rate limit allows more of; error answers as "vitapes.access.error", limited like any other
# message, so that a storm of bad requests cannot flood the log through them.
access_logger = logging.getLogger("vitapes.access")
error_access_logger = logging.getLogger("vitapes.access.error")

BUSY_RETRY_AFTER_S = 1
# Set in a request's scope by the server's protocol (service/server.py) when it arrived beyond the
# connection cap: answered here with the service's JSON 503 rather than uvicorn's plain text.
OVER_CAPACITY = "vitapes.over_capacity"
# How long an early answer waits for the rest of a body it does not read, as nginx's lingering_time
# and lingering_timeout: at most LINGER_S in all, and LINGER_IDLE_S between two chunks. A total of
# 5 s alone cut off urllib clients still steadily writing when 40 bodies of 52 MB came at once to
# these 2 cores (tests/e2e/test_hostile_load.py, once in a full suite): they saw a reset.
LINGER_S = 30.0
LINGER_IDLE_S = 5.0


def _too_large_message(limit: int) -> str:
    return f"request body is over the limit of {limit} bytes"


def _busy_message(budget: MemoryBudget) -> str:
    return (
        f"requests in flight hold {budget.used} of the {budget.total} bytes of memory allowed for "
        "request bodies; retry shortly"
    )


class BodyReader:
    """The request's `receive`, guarded: body bytes against the limit and, for a body without a
    length, the memory budget; the whole body against the read deadline. After the body is complete
    receive() only waits for a disconnect, with no deadline."""

    def __init__(
        self, receive: Receive, max_body_bytes: int, budget: MemoryBudget, charge_stream: bool, timeout_s: float
    ) -> None:
        self._receive, self._max, self._budget = receive, max_body_bytes, budget
        self._charge_stream, self._timeout_s = charge_stream, timeout_s
        self._deadline = time.monotonic() + timeout_s
        self.seen = 0
        self.charged = 0  # streamed-body bytes charged to the budget, released by the caller
        self.done = False

    async def receive(self) -> Message:
        if self.done:
            return await self._receive()
        try:
            message = await asyncio.wait_for(self._receive(), max(0.0, self._deadline - time.monotonic()))
        except TimeoutError:
            self.done = True
            raise RequestTimeout(
                f"the request body did not arrive within {self._timeout_s:g} s of its headers; send it without pauses"
            ) from None
        if message["type"] != "http.request":
            self.done = True
            return message
        self.done = not message.get("more_body", False)
        self._account(len(message.get("body", b"")))
        return message

    def _account(self, nbytes: int) -> None:
        self.seen += nbytes
        if self.seen > self._max:  # the route's exception handler answers 413
            raise PayloadTooLarge(_too_large_message(self._max))
        if self._charge_stream and nbytes:
            cost = nbytes * BODY_MEMORY_FACTOR
            if not self._budget.try_charge(cost):
                raise ServerBusy(_busy_message(self._budget))
            self.charged += cost


async def discard_body(
    receive: Receive, limit_bytes: int, within_s: float = LINGER_S, idle_s: float = LINGER_IDLE_S
) -> int:
    """Read and drop the rest of a request body: until it ends, the client leaves, `limit_bytes`
    were read, `within_s` passed, or no chunk came for `idle_s`. Returns the bytes dropped."""
    deadline, dropped = time.monotonic() + within_s, 0
    while dropped <= limit_bytes:
        try:
            message = await asyncio.wait_for(receive(), min(idle_s, deadline - time.monotonic()))
        except TimeoutError:
            break
        if message["type"] != "http.request":
            break
        dropped += len(message.get("body", b""))
        if not message.get("more_body", False):
            break
    return dropped


def lingering(send: Send, receive: Receive, body_pending: Callable[[], bool], limit_bytes: int) -> Send:
    """`send`, but while `body_pending()` the answer's last chunk is held back until the rest of the
    request body was discarded (discard_body): the client has written it all before the server closes."""

    async def wrapped(message: Message) -> None:
        if message["type"] == "http.response.body" and not message.get("more_body", False) and body_pending():
            await send({**message, "more_body": True})
            await discard_body(receive, limit_bytes)
            await send({"type": "http.response.body", "body": b""})
            return
        await send(message)

    return wrapped


class RequestGuard:
    """Admission, body guarding and counting for every HTTP request; `state.requests_in_flight`
    counts the requests inside the app, so that a drain can let them finish."""

    def __init__(self, app: ASGIApp, state: AppState) -> None:
        self.app = app
        self.state = state
        self.max_body_bytes = state.settings.max_body_bytes
        self.metrics: Metrics = state.metrics
        self.budget = state.budget or MemoryBudget(state.settings.inflight_budget())
        self.body_timeout_s = state.settings.body_timeout_s

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        context, token = request_context.begin(request_id_from(headers.get(REQUEST_ID_HEADER.encode())))
        status: dict[str, Any] = {"code": 500, "bytes_out": 0, "bytes_in": 0}
        started = time.monotonic()
        try:
            stamped = _stamping(send, context.id, status, lambda: self.state.draining)
            await self._serve(scope, receive, stamped, headers, status)
        finally:
            self._count(scope, status["code"])
            _access_log(scope, status, context, started)
            request_context.end(token)

    async def _serve(
        self, scope: Scope, receive: Receive, send: Send, headers: dict[bytes, bytes], status: dict[str, Any]
    ) -> None:
        declared = _content_length(headers)
        has_body = bool(declared) or (declared is None and b"transfer-encoding" in headers)
        refuse = lingering(send, receive, lambda: has_body, self.max_body_bytes)
        if scope.get(OVER_CAPACITY):
            await _answer(
                refuse,
                status,
                503,
                "too_many_connections",
                f"the server holds its limit of {self.state.settings.max_connections} open connections "
                "(VITAPES_MAX_CONNECTIONS); retry shortly, or reuse a connection",
                extra=[(b"retry-after", str(BUSY_RETRY_AFTER_S).encode())],
            )
            return
        charge = await self._admit(declared, refuse, status)
        if charge is None:
            return
        reader = BodyReader(
            receive,
            self.max_body_bytes,
            self.budget,
            charge_stream=declared is None and b"transfer-encoding" in headers,
            timeout_s=self.body_timeout_s,
        )

        def body_pending() -> bool:
            return has_body and not reader.done

        self.state.requests_in_flight += 1
        try:
            await self.app(scope, reader.receive, lingering(send, receive, body_pending, self.max_body_bytes))
        finally:
            self.state.requests_in_flight -= 1
            self.budget.release(charge + reader.charged)
            status["bytes_in"] = reader.seen

    async def _admit(self, declared: int | None, send: Send, status: dict[str, Any]) -> int | None:
        """The bytes to charge for a request of this Content-Length, or None once it was refused."""
        if declared is not None and declared > self.max_body_bytes:
            await _answer(send, status, 413, "payload_too_large", _too_large_message(self.max_body_bytes))
            return None
        charge = (declared or 0) * BODY_MEMORY_FACTOR
        if charge > self.budget.total:  # could never be admitted: retrying would not help
            await _answer(
                send,
                status,
                413,
                "payload_too_large",
                f"a body of {declared} bytes needs about "
                f"{charge} bytes of memory; this service allows {self.budget.total} for bodies in flight",
            )
            return None
        if charge and not self.budget.try_charge(charge):
            # At once, before the body is read; the answer lingers (`lingering`) until the client
            # has written the rest, so that every client reads it.
            await _answer(
                send,
                status,
                503,
                "server_busy",
                _busy_message(self.budget),
                extra=[(b"retry-after", str(BUSY_RETRY_AFTER_S).encode())],
            )
            return None
        return charge

    def _count(self, scope: Scope, code: int) -> None:
        route = scope.get("route")
        endpoint = getattr(route, "path", None) or "unmatched"
        self.metrics.observe_request(endpoint, code)


def _stamping(send: Send, request_id: str, status: dict[str, Any], draining: Callable[[], bool]) -> Send:
    """`send` that puts X-Request-ID on the answer and notes its status and body bytes. While the
    service drains, every answer also says `Connection: close`, so that a keep-alive client does not
    send its next request on a connection that is about to close."""

    async def stamped(message: Message) -> None:
        if message["type"] == "http.response.start":
            status["code"] = message["status"]
            headers = [*message.get("headers", []), (b"x-request-id", request_id.encode())]
            if draining():
                headers = [(k, v) for k, v in headers if k.lower() != b"connection"] + [(b"connection", b"close")]
            message = {**message, "headers": headers}
        elif message["type"] == "http.response.body":
            status["bytes_out"] += len(message.get("body", b""))
        await send(message)

    return stamped


def _access_log(scope: Scope, status: dict[str, Any], context: RequestContext, started: float) -> None:
    """One line per request; under JSON logging its fields are the record's own (`access`)."""
    fields = {
        "method": scope.get("method"),
        "path": scope.get("path"),
        "status": status["code"],
        "model": context.model,
        "pairs": context.pairs,
        "bytes_in": status["bytes_in"],
        "bytes_out": status["bytes_out"],
        "queue_ms": context.queue_ms,
        "engine_ms": context.inference_ms,
        "total_ms": round((time.monotonic() - started) * 1000, 3),
        "request_id": context.id,
    }
    (access_logger if status["code"] < 400 else error_access_logger).info(
        "%s %s %s model=%s pairs=%d in=%d out=%d queue_ms=%s engine_ms=%s total_ms=%s",
        *(fields[k] for k in ("method", "path", "status", "model", "pairs", "bytes_in", "bytes_out")),
        fields["queue_ms"],
        fields["engine_ms"],
        fields["total_ms"],
        extra={"access": fields},
    )


def _content_length(headers: dict[bytes, bytes]) -> int | None:
    raw = headers.get(b"content-length")
    return int(raw) if raw is not None and raw.isdigit() else None


async def _answer(
    send: Send,
    status: dict[str, Any],
    code: int,
    error: str,
    message: str,
    extra: list[tuple[bytes, bytes]] | None = None,
) -> None:
    body = error_body(error, message)
    status["code"] = code
    await send(
        {
            "type": "http.response.start",
            "status": code,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
                (b"connection", b"close"),
                *(extra or []),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})
