"""Handing a parsed request to the batcher: its deadline, and withdrawal when the client leaves."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

import numpy as np
from fastapi import Request
from fastapi.exceptions import RequestValidationError

from service.errors import ClientGone
from service.serving.batcher import BatchResult, DynamicBatcher, Reservation
from service.settings import Settings

TIMEOUT_HEADER = "x-request-timeout-ms"
PRIORITY_HEADER = "x-priority"
PRIORITIES = ("realtime", "bulk")  # the batcher's lanes


def request_timeout_s(request: Request, settings: Settings) -> float:
    return timeout_s(
        request.headers.get(TIMEOUT_HEADER), settings.request_timeout_ms, ("header", "X-Request-Timeout-Ms")
    )


def timeout_s(raw: str | None, limit_ms: float, where: tuple[str, ...]) -> float:
    """A client's deadline in milliseconds (absent: the server's), at most the server's -> seconds;
    anything but a positive number is a 422 that names the place (`where`)."""
    if raw is None:
        return limit_ms / 1000
    try:
        value = float(raw)
    except ValueError:
        value = -1
    if not value > 0:
        raise RequestValidationError(
            [{"loc": where, "msg": "must be a positive number of milliseconds", "type": "value_error"}]
        )
    return min(value, limit_ms) / 1000


def priority_of(value: str | None, where: tuple[str, ...]) -> str:
    """A request's lane from its header, parameter or field (absent: bulk); anything else is a 422
    that names the place (`where`, as a validation error's `loc`)."""
    if value is None:
        return "bulk"
    if value not in PRIORITIES:
        raise RequestValidationError(
            [{"loc": where, "msg": f"must be one of {', '.join(PRIORITIES)}, not {value!r}", "type": "value_error"}]
        )
    return value


async def _wait_disconnect(request: Request) -> None:
    while True:
        message = await request.receive()
        if message["type"] == "http.disconnect":
            return


@dataclass(frozen=True)
class Caller:
    """Who waits for a request's answer, whatever the transport: how long it may wait, and a
    coroutine that returns when it has gone (its work is then withdrawn), and the batcher's lane
    its pairs take (`realtime`: a control loop's frame)."""

    timeout_s: float
    gone: Callable[[], Awaitable[None]]
    priority: str = "bulk"


def http_caller(request: Request, settings: Settings) -> Caller:
    priority = priority_of(request.headers.get(PRIORITY_HEADER), ("header", "X-Priority"))
    return Caller(request_timeout_s(request, settings), lambda: _wait_disconnect(request), priority)


async def submit(
    caller: Caller,
    batcher: DynamicBatcher,
    tensors: dict[str, np.ndarray],
    timeout_s: float,
    reservation: Reservation | None = None,
) -> BatchResult:
    """Submit to the batcher; if the caller leaves first, withdraw the request."""
    job = asyncio.ensure_future(batcher.submit(tensors, timeout_s, reservation))
    watcher = asyncio.ensure_future(caller.gone())
    try:
        done, _ = await asyncio.wait({job, watcher}, return_when=asyncio.FIRST_COMPLETED)
    finally:  # also when this task is cancelled (a stream's client gone): nothing left pending
        watcher.cancel()
        if not job.done():
            job.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await job
    if job in done:
        return job.result()
    raise ClientGone
