"""API keys: `Authorization: Bearer <key>` on the endpoints that change state, or on every endpoint
but the probes and the docs (VITAPES_API_KEY_SCOPE=all).

Keys come from VITAPES_API_KEY and VITAPES_API_KEYS (a comma-separated list): during a rotation
both the old and the new key are accepted, so clients move one by one without downtime. Keys are
compared in constant time and never logged; the start-up log says how many are accepted.

Without a key, writes are open only where nobody else can reach them: on a loopback bind (`make
serve`). A service bound to any other address (the container's 0.0.0.0) refuses them with 403
until a key is set, or VITAPES_OPEN_WRITES=true says that open writes are meant.

The checks are FastAPI dependencies on the routes (`writes(settings)`, `reads(settings)`), so the
served openapi.json carries the Bearer security scheme on exactly the operations that need a key
(none while no key is set, as in the committed openapi.json of the default settings).
"""

from __future__ import annotations

import hmac
import ipaddress
from typing import Any

from fastapi import Depends
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.errors import Forbidden, Unauthorized
from service.settings import Settings

# A key shorter than this is guessable: it works, with a warning at start-up.
SHORT_KEY = 16

_bearer = HTTPBearer(auto_error=False, description="an API key (VITAPES_API_KEY or one of VITAPES_API_KEYS)")


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:  # a host name: it may resolve to anything
        return False


def accepted_keys(settings: Settings) -> list[bytes]:
    """Every key a request may present: VITAPES_API_KEY and each of VITAPES_API_KEYS, blanks dropped."""
    keys = [settings.api_key.get_secret_value()] if settings.api_key else []
    if settings.api_keys:
        keys += settings.api_keys.get_secret_value().split(",")
    return [k.strip().encode() for k in keys if k.strip()]


def write_mode(settings: Settings) -> str:
    """How requests are guarded, in words (the start-up log says it; never a key itself)."""
    keys = accepted_keys(settings)
    if keys:
        which = "every endpoint but the probes and docs needs" if settings.api_key_scope == "all" else "writes need"
        return f"{which} an API key ({len(keys)} accepted)"
    if settings.open_writes:
        return f"writes are open to anyone who reaches {settings.host} (VITAPES_OPEN_WRITES=true)"
    if is_loopback(settings.host):
        return f"writes are open on the loopback bind {settings.host} (no VITAPES_API_KEY)"
    return (
        f"writes are refused: {settings.host} is not a loopback address and VITAPES_API_KEY is not set "
        "(set it, or VITAPES_OPEN_WRITES=true)"
    )


def short_keys(settings: Settings) -> int:
    """How many accepted keys are shorter than SHORT_KEY characters (the start-up log warns)."""
    return sum(len(k) < SHORT_KEY for k in accepted_keys(settings))


def check_key(token: str | None, keys: list[bytes]) -> None:
    """401 without a Bearer key, 403 with a wrong one. Every key is compared, so the time taken
    says nothing about which key came close."""
    if not token:
        raise Unauthorized("this endpoint needs 'Authorization: Bearer <key>' (VITAPES_API_KEY)")
    if not sum(hmac.compare_digest(token.encode(), key) for key in keys):
        raise Forbidden("the API key is wrong")


def check_authorization(header: str | None, keys: list[bytes]) -> None:
    """check_key on an `Authorization` value as it came (`Bearer <key>`): the gRPC metadata and the
    WebSocket handshake, which FastAPI's dependencies do not cover."""
    scheme, _, token = (header or "").partition(" ")
    check_key(token if scheme.lower() == "bearer" else None, keys)


def _token(credentials: HTTPAuthorizationCredentials | None) -> str | None:
    return credentials.credentials if credentials is not None else None


def writes(settings: Settings) -> list[Any]:
    """The dependency of an endpoint that changes state. Only a service with a key declares the
    Bearer scheme on it: without one, nothing a client could send opens it (loopback: open to all;
    beyond: 403 until a key is set)."""
    keys = accepted_keys(settings)
    if keys:

        async def keyed(credentials: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> None:
            check_key(_token(credentials), keys)

        return [Depends(keyed)]

    async def keyless() -> None:
        if not (settings.open_writes or is_loopback(settings.host)):
            raise Forbidden(
                f"this service listens on {settings.host}, beyond loopback, and has no API key: writes are "
                "refused. Set VITAPES_API_KEY and send 'Authorization: Bearer <key>' (or set "
                "VITAPES_OPEN_WRITES=true to allow anyone who reaches it to change the gallery)"
            )

    return [Depends(keyless)]


def reads(settings: Settings) -> list[Any]:
    """The dependency of an endpoint that only reads or computes: none unless VITAPES_API_KEY_SCOPE=all."""
    if settings.api_key_scope != "all":
        return []
    keys = accepted_keys(settings)

    async def guard(credentials: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> None:
        check_key(_token(credentials), keys)  # Settings refuses scope=all without a key

    return [Depends(guard)]
