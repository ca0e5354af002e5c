"""The API key: `Authorization: Bearer <VITAPES_API_KEY>` on the endpoints that change state."""

from __future__ import annotations

import hmac

from fastapi import Request

from service.errors import Forbidden, Unauthorized
from service.settings import Settings


def check_key(request: Request, settings: Settings) -> None:
    if settings.api_key is None:
        return
    header = request.headers.get("authorization", "")
    scheme, _, token = header.partition(" ")
    if scheme.lower() != "bearer" or not token:
        raise Unauthorized("this endpoint needs 'Authorization: Bearer <VITAPES_API_KEY>'")
    if not hmac.compare_digest(token.encode(), settings.api_key.get_secret_value().encode()):
        raise Forbidden("the API key is wrong")
