"""The ASGI shapes the middleware passes around. What it notes of one request's exchange is
service/serving/access_log.py's `Exchange`, as every transport notes it."""

from __future__ import annotations

from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

from service.serving.access_log import Exchange

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

__all__ = ["ASGIApp", "Exchange", "Message", "Receive", "Scope", "Send"]
