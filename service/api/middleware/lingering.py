"""Lingering close. An answer sent before the request's body was read (a refusal at admission, a
full queue, a limit) lingers, as nginx's lingering_close does: its last chunk waits until the rest
of the body has been read and discarded (at most the body limit, within LINGER_S and LINGER_IDLE_S
between chunks). A client that writes its whole body before it reads (Python's urllib, requests)
would otherwise see the connection reset, since a socket closed with unread data answers the peer's
writes with a reset, and never read the answer.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable

from service.api.middleware.asgi import Message, Receive, Send

# How long an early answer waits for the rest of a body it does not read, as nginx's lingering_time
# and lingering_timeout: at most LINGER_S in all, and LINGER_IDLE_S between two chunks. A short total
# alone cut off urllib clients still steadily writing when many large bodies came at once to a small
# machine (tests/e2e/test_hostile_load.py): they saw a reset.
LINGER_S = 30.0
LINGER_IDLE_S = 5.0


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
