"""Who waits for a request's answer, whatever the transport: its deadline, its lane in the batcher,
and how to tell that it has gone.

The transports read the raw values (an HTTP header, a gRPC parameter, a stream's query) and hand
them here; a bad one is the project's InvalidRequest, which every transport answers as a client's
mistake (HTTP 422, gRPC INVALID_ARGUMENT, a stream's error frame).
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any

from service.errors import InvalidRequest
from service.serving.lanes import BULK, LANES


async def never() -> None:
    """A caller that cannot be seen leaving (its transport cancels the task instead)."""
    await asyncio.Event().wait()


@dataclass(frozen=True)
class Caller:
    """`timeout_s`: how long it may wait for its answer; `gone()` returns when it has left (its work
    is then withdrawn); `priority`: the batcher's lane its pairs take (`realtime`: a control loop's
    frame)."""

    timeout_s: float
    gone: Callable[[], Awaitable[None]] = never
    priority: str = BULK


def timeout_s(raw: str | None, limit_ms: float, where: str) -> float:
    """A client's deadline in milliseconds (absent: the server's), at most the server's -> seconds;
    anything but a positive number is InvalidRequest naming the place (`where`: "header.X-...")."""
    if raw is None:
        return limit_ms / 1000
    try:
        value = float(raw)
    except ValueError:
        value = -1
    if not value > 0:
        raise InvalidRequest(f"{where}: must be a positive number of milliseconds")
    return min(value, limit_ms) / 1000


def lane_of(value: Any, where: str) -> str:
    """A request's lane from its header, parameter or field (absent: bulk); anything else, a
    string or not, is InvalidRequest naming the place (`where`)."""
    if value is None:
        return BULK
    if value not in LANES:
        raise InvalidRequest(f"{where}: must be one of {', '.join(LANES)}, not {value!r}")
    return str(value)
