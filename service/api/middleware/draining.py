"""Drain refusal of keep-alive: while the service drains, every answer says `Connection: close`, so
that a keep-alive client does not send its next request on a connection that is about to close."""

from __future__ import annotations

from collections.abc import Callable

from service.api.middleware.asgi import Message, Send


def closing_while_draining(send: Send, draining: Callable[[], bool]) -> Send:
    """`send` whose answer headers, while `draining()`, end with `Connection: close` (any
    Connection header the app set is dropped)."""

    async def wrapped(message: Message) -> None:
        if message["type"] == "http.response.start" and draining():
            headers = [(k, v) for k, v in message.get("headers", []) if k.lower() != b"connection"]
            message = {**message, "headers": [*headers, (b"connection", b"close")]}
        await send(message)

    return wrapped
