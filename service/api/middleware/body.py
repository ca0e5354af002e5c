"""The request body as the app reads it: against the body limit (413), the memory budget for a body
without a length (503 `server_busy`), and the body-read deadline (408 `request_timeout`)."""

from __future__ import annotations

import asyncio
import time

from service.api.middleware.asgi import Message, Receive
from service.errors import PayloadTooLarge, RequestTimeout, ServerBusy
from service.serving.memory_budget import BODY_MEMORY_FACTOR, MemoryBudget


def too_large_message(limit: int) -> str:
    return f"request body is over the limit of {limit} bytes"


def busy_message(budget: MemoryBudget) -> str:
    return (
        f"requests in flight hold {budget.used} of the {budget.total} bytes of memory allowed for "
        "request bodies; retry shortly"
    )


def content_length(headers: dict[bytes, bytes]) -> int | None:
    """The declared body length in bytes, or None when absent or not a plain number."""
    raw = headers.get(b"content-length")
    return int(raw) if raw is not None and raw.isdigit() else None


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
            raise PayloadTooLarge(too_large_message(self._max))
        if self._charge_stream and nbytes:
            cost = nbytes * BODY_MEMORY_FACTOR
            if not self._budget.try_charge(cost):
                raise ServerBusy(busy_message(self._budget))
            self.charged += cost
