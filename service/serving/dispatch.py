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


def request_timeout_s(request: Request, settings: Settings) -> float:
    default = settings.request_timeout_ms
    raw = request.headers.get(TIMEOUT_HEADER)
    if raw is None:
        return default / 1000
    try:
        value = float(raw)
    except ValueError:
        value = -1
    if not value > 0:
        raise RequestValidationError(
            [
                {
                    "loc": ("header", "X-Request-Timeout-Ms"),
                    "msg": "must be a positive number of milliseconds",
                    "type": "value_error",
                }
            ]
        )
    return min(value, default) / 1000


async def _wait_disconnect(request: Request) -> None:
    while True:
        message = await request.receive()
        if message["type"] == "http.disconnect":
            return


@dataclass(frozen=True)
class Caller:
    """Who waits for a request's answer, whatever the transport: how long it may wait, and a
    coroutine that returns when it has gone (its work is then withdrawn)."""

    timeout_s: float
    gone: Callable[[], Awaitable[None]]


def http_caller(request: Request, settings: Settings) -> Caller:
    return Caller(request_timeout_s(request, settings), lambda: _wait_disconnect(request))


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
    done, _ = await asyncio.wait({job, watcher}, return_when=asyncio.FIRST_COMPLETED)
    if job in done:
        watcher.cancel()
        return job.result()
    job.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await job
    raise ClientGone
