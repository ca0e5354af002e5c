"""The answer's request id (X-Request-ID) and the one access-log line per request (its format is
service/serving/access_log.py's, shared with the streams' frames)."""

from __future__ import annotations

from service.api.middleware.asgi import Exchange, Message, Scope, Send
from service.serving import access_log
from service.serving.request_context import RequestContext


def stamping(send: Send, request_id: str, exchange: Exchange) -> Send:
    """`send` that puts X-Request-ID on the answer and notes its status and body bytes in `exchange`."""

    async def stamped(message: Message) -> None:
        if message["type"] == "http.response.start":
            exchange.status = message["status"]
            message = {**message, "headers": [*message.get("headers", []), (b"x-request-id", request_id.encode())]}
        elif message["type"] == "http.response.body":
            exchange.bytes_out += len(message.get("body", b""))
        await send(message)

    return stamped


def log_access(scope: Scope, exchange: Exchange, context: RequestContext, started: float) -> None:
    """The request's one access-log line, as every transport writes it (service/serving/access_log.py)."""
    access_log.log_access(str(scope.get("method")), str(scope.get("path")), exchange, context, started)
