"""Running the app under uvicorn with a graceful drain on SIGTERM.

On the first SIGTERM/SIGINT readiness goes 503 and new work is refused at once; requests already
inside, queued and in-flight work finish (at most VITAPES_DRAIN_S); then the listener stops taking
connections without resetting any queued in the kernel, uvicorn closes and the process exits 0.
A second signal stops at once.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import json
import logging
import socket
import struct
import sys
import time
from types import FrameType
from typing import Any

import uvicorn
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from service.api.middleware import OVER_CAPACITY
from service.app import create_app
from service.serving.app_state import AppState
from service.serving.log_limit import RateLimitFilter
from service.serving.process_memory import limit_arenas
from service.serving.request_context import RequestIdFilter
from service.settings import Settings

logger = logging.getLogger(__name__)

LAST_ANSWERS_S = 0.5  # after the listener closes, for the answers of requests already received
ACCEPT_QUEUE_DRAIN_S = 1.0  # at most, for the connections the kernel had queued to be accepted
ACCESS_LOG_BURST = 200  # access-log lines per 10 s at most; the rest are counted, as other floods are


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        entry = {
            "ts": round(record.created, 3),
            "level": record.levelname.lower(),
            "logger": record.name,
            "message": record.getMessage(),
        }
        request_id = getattr(record, "request_id", "-")
        if request_id != "-":
            entry["request_id"] = request_id
        entry.update(getattr(record, "access", {}))  # an access-log line's fields
        if record.exc_info:
            entry["exc"] = self.formatException(record.exc_info)
        return json.dumps(entry)


def configure_logging(settings: Settings) -> None:
    handler = logging.StreamHandler(sys.stderr)
    if settings.log_format == "json":
        handler.setFormatter(JsonFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s [%(request_id)s]: %(message)s"))
    handler.addFilter(RequestIdFilter())
    # A flood of bad requests must not flood the log; the access log has a larger allowance.
    handler.addFilter(RateLimitFilter(bursts={"vitapes.access": ACCESS_LOG_BURST}))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(settings.log_level.upper())


class IdleTimeoutHttpTools(HttpToolsProtocol):
    """uvicorn's httptools protocol (its parser is C; uvicorn's h11 protocol, served before, is pure
    Python and held the event loop for most of its time per /predict request at saturation), with
    its idle timer (keep-alive) armed whenever no request is being served: uvicorn arms it only
    after a response and cancels it on any data, so a client that connects and sends nothing,
    sends half a request head, or stops in the middle of a body nobody reads would hold its
    connection (and a file descriptor) forever."""

    upgraded = False  # to a WebSocket: the transport is another protocol's now

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm_idle_timer()

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        if (self.cycle is None or self.cycle.response_complete) and not self.upgraded:
            self._arm_idle_timer()

    def on_headers_complete(self) -> None:
        """Beyond the connection cap (VITAPES_MAX_CONNECTIONS) uvicorn would answer its own plain-text
        503; the request is flagged instead, and the app answers it with the service's JSON 503."""
        limit = self.limit_concurrency
        over = limit is not None and (len(self.connections) >= limit or len(self.tasks) >= limit)
        if over:
            self.scope[OVER_CAPACITY] = True  # type: ignore[literal-required]
        self.limit_concurrency = None
        try:
            super().on_headers_complete()
        finally:
            self.limit_concurrency = limit

    def handle_websocket_upgrade(self) -> None:
        """The connection becomes a WebSocket (/stream), which has its own pings: the HTTP idle timer
        armed at connect must not close it."""
        self.upgraded = True
        self._unset_keepalive_if_required()
        super().handle_websocket_upgrade()

    def _arm_idle_timer(self) -> None:
        if self.timeout_keep_alive_task is None and not self.transport.is_closing():
            self.timeout_keep_alive_task = self.loop.call_later(
                self.timeout_keep_alive, self.timeout_keep_alive_handler
            )


class _SockFilter(ctypes.Structure):
    _fields_ = [("code", ctypes.c_uint16), ("jt", ctypes.c_uint8), ("jf", ctypes.c_uint8), ("k", ctypes.c_uint32)]


class _SockFprog(ctypes.Structure):
    _fields_ = [("len", ctypes.c_ushort), ("filter", ctypes.POINTER(_SockFilter))]


SO_ATTACH_FILTER = 26  # Linux
# A classic BPF program for a listening TCP socket, which sees each segment from its TCP header on:
# drop a segment with SYN set (byte 13, bit 0x02), pass the rest, so the handshakes under way finish.
_DROP_SYN = ((0x30, 0, 0, 13), (0x45, 0, 1, 0x02), (0x06, 0, 0, 0), (0x06, 0, 0, 0xFFFFFFFF))


def refuse_new_connections(sock: Any) -> bool:
    """Make the kernel drop new connection attempts on a listening socket while those it already
    queued are still accepted (Linux; False where it cannot). A listener closed with connections in
    its accept queue resets them: each is a client whose request would be lost. A dropped SYN is
    retried by the client a second later, and by then the closed port refuses it cleanly."""
    program = (_SockFilter * len(_DROP_SYN))(*(_SockFilter(*op) for op in _DROP_SYN))
    fprog = _SockFprog(len(_DROP_SYN), program)
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, bytes(fprog))  # the kernel copies the program
    except (OSError, AttributeError):
        return False
    return True


def accept_queue_length(sock: Any) -> int:
    """Connections the kernel holds for accept() on a listening socket (Linux: TCP_INFO's `unacked`
    for a listener is its accept queue); 0 where it cannot be read."""
    with contextlib.suppress(OSError, AttributeError, struct.error):
        info = sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_INFO, 104)
        return int(struct.unpack_from("I", info, 24)[0])
    return 0


async def close_listeners(servers: list[asyncio.Server]) -> None:
    """Stop taking connections without resetting any: refuse new ones, let the event loop accept
    what the kernel already queued (each gets its answer and `Connection: close`), then close."""
    sockets = [sock for server in servers for sock in server.sockets]
    if all(refuse_new_connections(sock) for sock in sockets):
        end = time.monotonic() + ACCEPT_QUEUE_DRAIN_S
        while any(accept_queue_length(sock) for sock in sockets) and time.monotonic() < end:
            await asyncio.sleep(0.005)
        await asyncio.sleep(0.02)  # the loop's accept callbacks for the last ones
    for server in servers:
        server.close()


class DrainingServer(uvicorn.Server):
    def __init__(self, config: uvicorn.Config, state: AppState) -> None:
        super().__init__(config)
        self.state = state
        self._drain_task: asyncio.Task[None] | None = None

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        if self._drain_task is not None or self.state.models is None:
            super().handle_exit(sig, frame)  # second signal, or nothing to drain: stop now
            return
        logger.info("signal %d: draining (readiness 503, refusing new work)", sig)
        self.state.draining = True
        loop = asyncio.get_event_loop()
        self._drain_task = loop.create_task(self._drain())

    async def _drain(self) -> None:
        assert self.state.models is not None
        end = time.monotonic() + self.state.settings.drain_s
        # Requests already inside (reading, parsing, decoding) finish first; new ones get 503.
        while self.state.requests_in_flight and time.monotonic() < end:
            await asyncio.sleep(0.01)
        for loaded in self.state.models.loaded():
            await loaded.batcher.stop(max(0.0, end - time.monotonic()))
        # Stop accepting before the connections close: a client that was told `Connection: close`
        # and connects again is refused, instead of having its next request reset mid-way when
        # uvicorn closes the connections. Requests already received still get their answers.
        await close_listeners(self.servers)
        grace_end = time.monotonic() + LAST_ANSWERS_S
        while time.monotonic() < grace_end:
            await asyncio.sleep(0.05)  # let the last answers (503 while draining) be written
        logger.info("drained; shutting down")
        self.should_exit = True  # not handle_exit: uvicorn would re-raise the signal (exit 143)


def serve(settings: Settings) -> int:
    capped = limit_arenas(settings.malloc_arenas)  # first: before any thread of the server makes an arena
    configure_logging(settings)
    if capped:
        logger.info("malloc arenas: at most %d (VITAPES_MALLOC_ARENAS)", settings.malloc_arenas)
    app = create_app(settings)
    # limit_concurrency: beyond that many open connections uvicorn answers 503 and closes.
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        log_config=None,
        http=IdleTimeoutHttpTools,
        timeout_graceful_shutdown=max(1, int(settings.drain_s)),
        access_log=False,
        limit_concurrency=settings.max_connections,
        timeout_keep_alive=settings.keep_alive_s,
        ws_max_size=settings.max_body_bytes,  # a /stream message is a /predict body
    )
    server = DrainingServer(config, app.state.vitapes)
    server.run()
    return 0 if server.started else 1
