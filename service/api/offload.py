"""Large request bodies: read without a final copy, and parsed (JSON parsing and validation,
base64 decoding) off the event loop.

A 50 MB JSON body takes tens of milliseconds to parse and as long again to decode; on the loop
that would stall every other request, health probes included. One thread does this for every
request: the steps hold the GIL, so more threads would not parse faster, they would only take
the GIL from the event loop more often; and one thread serves requests first in, first out, so
under load the earliest finish in time instead of all finishing late. Small bodies stay on the
loop, where a thread hop would cost more than the work.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

from starlette.requests import Request

from service.serving import request_context
from service.serving.request_context import RequestContext
from service.serving.threads import name_os_thread

T = TypeVar("T")

OFF_LOOP_BYTES = 64 * 1024

# Not lowered in priority, unlike the decoding threads: this thread holds the GIL, and while a
# deprioritised holder waits for a core the event loop would wait with it.
_PARSER = ThreadPoolExecutor(max_workers=1, thread_name_prefix="parse", initializer=name_os_thread)


async def read_body(request: Request) -> bytearray:
    """The whole body, appended chunk by chunk as it arrives: a large body is never joined in one
    copy, which alone would hold the GIL for a noticeable time (docs/api.md, the event loop)."""
    body = bytearray()
    async for chunk in request.stream():
        body += chunk
    return body


async def run_sized(nbytes: int, fn: Callable[..., T], *args: object) -> T:
    """fn(*args), in the parsing thread when the input is over OFF_LOOP_BYTES; its CPU time goes
    to the request's `parse_cpu_s` (/stats' `cpu_ms.parse`)."""
    context = request_context.current()  # read here: an executor's thread does not carry it
    if nbytes > OFF_LOOP_BYTES:
        return await asyncio.get_running_loop().run_in_executor(_PARSER, _timed, context, fn, *args)
    return _timed(context, fn, *args)


def _timed(context: RequestContext | None, fn: Callable[..., T], *args: object) -> T:
    start = time.thread_time()
    try:
        return fn(*args)
    finally:
        if context is not None:
            context.parse_cpu_s += time.thread_time() - start
