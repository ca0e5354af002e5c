"""The API key: `Authorization: Bearer <VITAPES_API_KEY>` on the endpoints that change state.

Without a key, writes are open only where nobody else can reach them: on a loopback bind (`make
serve`). A service bound to any other address (the container's 0.0.0.0) refuses them with 403
until VITAPES_API_KEY is set, or VITAPES_OPEN_WRITES=true says that open writes are meant.
"""

from __future__ import annotations

import hmac
import ipaddress

from fastapi import Request

from service.errors import Forbidden, Unauthorized
from service.settings import Settings


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:  # a host name: it may resolve to anything
        return False


def write_mode(settings: Settings) -> str:
    """How writes are guarded, in words (the start-up log says it)."""
    if settings.api_key is not None:
        return "writes need the API key (VITAPES_API_KEY)"
    if settings.open_writes:
        return f"writes are open to anyone who reaches {settings.host} (VITAPES_OPEN_WRITES=true)"
    if is_loopback(settings.host):
        return f"writes are open on the loopback bind {settings.host} (no VITAPES_API_KEY)"
    return (
        f"writes are refused: {settings.host} is not a loopback address and VITAPES_API_KEY is not set "
        "(set it, or VITAPES_OPEN_WRITES=true)"
    )


def check_key(request: Request, settings: Settings) -> None:
    if settings.api_key is None:
        if settings.open_writes or is_loopback(settings.host):
            return
        raise Forbidden(
            f"this service listens on {settings.host}, beyond loopback, and has no API key: writes are refused. "
            "Set VITAPES_API_KEY and send 'Authorization: Bearer <key>' (or set VITAPES_OPEN_WRITES=true "
            "to allow anyone who reaches it to change the gallery)"
        )
    header = request.headers.get("authorization", "")
    scheme, _, token = header.partition(" ")
    if scheme.lower() != "bearer" or not token:
        raise Unauthorized("this endpoint needs 'Authorization: Bearer <VITAPES_API_KEY>'")
    if not hmac.compare_digest(token.encode(), settings.api_key.get_secret_value().encode()):
        raise Forbidden("the API key is wrong")
