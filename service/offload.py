"""Running CPU-heavy request steps (JSON parsing and validation, base64 decoding) off the event loop.

A 50 MB JSON body takes tens of milliseconds to parse and as long again to decode; on the loop
that would stall every other request, health probes included. Small bodies stay on the loop,
where a thread hop would cost more than the work.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")

OFF_LOOP_BYTES = 64 * 1024


async def run_sized(nbytes: int, fn: Callable[..., T], *args: object) -> T:
    """fn(*args), in a worker thread when the input is over OFF_LOOP_BYTES."""
    if nbytes > OFF_LOOP_BYTES:
        return await asyncio.to_thread(fn, *args)
    return fn(*args)
