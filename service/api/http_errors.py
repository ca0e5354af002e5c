"""The one place where errors become HTTP responses: {"error": {"code", "message"}}.

Domain exceptions map to their status; FastAPI's validation errors become 422 with a readable
message; anything unexpected is logged with its traceback and answered with a generic 500.
"""

from __future__ import annotations

import json
import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import Response
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect
from starlette.routing import Match

from service import errors
from service.api.schemas import ErrorResponse

logger = logging.getLogger(__name__)

STATUS: dict[type[errors.DomainError], int] = {
    errors.BadImage: 400,
    errors.BadTensor: 400,
    errors.LoadFailed: 400,  # as Triton answers a failed load
    errors.UnsupportedImage: 400,
    errors.ImageTooLarge: 413,
    errors.TooManyPairs: 413,
    errors.PayloadTooLarge: 413,
    errors.UnsupportedMediaType: 415,
    errors.InvalidRequest: 422,
    errors.Unauthorized: 401,
    errors.Forbidden: 403,
    errors.UnknownReference: 404,
    errors.NoSensorFrame: 404,
    errors.UnknownSensor: 422,  # after its subclass NoSensorFrame: the first match wins
    errors.UnknownModel: 404,
    errors.ReferenceConflict: 409,
    errors.RequestTimeout: 408,
    errors.QueueFull: 503,
    errors.ServerBusy: 503,
    errors.NotReady: 503,
    errors.GalleryUnavailable: 503,
    errors.EngineTimeout: 503,  # before EngineFailed, its base class
    errors.StorageFull: 507,
    errors.DeadlineExceeded: 504,
    errors.EngineFailed: 500,
}

# Shown in openapi.json for every route that can fail.
ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorResponse, "description": text}
    for code, text in {
        400: "undecodable or unsupported image, bad tensor, or a model that failed to load",
        401: "missing API key",
        403: "wrong API key",
        404: "unknown reference or model",
        408: "body not received in time",
        409: "reference id conflict",
        413: "body, image or pair count over the limit",
        415: "wrong content type",
        422: "request does not match the schema",
        503: "queue full or memory budget busy (Retry-After), engine watchdog, not ready, or gallery "
        "database unreachable",
        504: "deadline passed before the request was computed",
        507: "disk full; nothing was changed",
    }.items()
}


def error_body(code: str, message: str) -> bytes:
    """The JSON of every error answer, also for the ASGI middleware that answers before routing."""
    return json.dumps({"error": {"code": code, "message": message}}).encode()


def error_response(status: int, code: str, message: str, headers: dict[str, str] | None = None) -> Response:
    return Response(error_body(code, message), status_code=status, headers=headers, media_type="application/json")


def _service_error(_: Request, exc: Exception) -> Response:
    assert isinstance(exc, errors.DomainError)
    status = status_of(exc)
    headers = None
    if isinstance(exc, errors.QueueFull):
        headers = {"Retry-After": str(max(1, round(exc.retry_after_s)))}
    elif isinstance(exc, errors.NotReady | errors.ServerBusy | errors.EngineTimeout | errors.GalleryUnavailable):
        headers = {"Retry-After": "1"}
    elif isinstance(exc, errors.RequestTimeout):
        headers = {"Connection": "close"}  # the rest of the body may still come: this stream is done
    elif isinstance(exc, errors.Unauthorized):
        headers = {"WWW-Authenticate": "Bearer"}
    if status >= 500 and not isinstance(
        exc,
        errors.QueueFull | errors.ServerBusy | errors.NotReady | errors.DeadlineExceeded | errors.GalleryUnavailable,
    ):
        logger.error("%s: %s", exc.code, exc.message)
    return error_response(status, exc.code, exc.message, headers)


def validation_message(exc: RequestValidationError) -> str:
    """A schema violation in words: where, and what is wrong, for the first few."""
    parts = []
    for err in exc.errors()[:5]:
        loc = ".".join(str(p) for p in err.get("loc", ()) if p != "body") or "body"
        parts.append(f"{loc}: {err.get('msg', 'invalid')}")
    return "; ".join(parts) or "the request is invalid"


def status_of(exc: errors.DomainError) -> int:
    return next((s for cls, s in STATUS.items() if isinstance(exc, cls)), 500)


def _validation_error(_: Request, exc: Exception) -> Response:
    assert isinstance(exc, RequestValidationError)
    return error_response(422, "invalid_request", validation_message(exc))


HTTP_METHODS = ("GET", "HEAD", "POST", "PUT", "DELETE", "PATCH", "OPTIONS")


def allowed_methods(request: Request) -> list[str]:
    """Every method some route takes at this path. Starlette's 405 names only those of the first
    route that matched the path (GET /references, not POST /references too). Each method is tried
    against the routes (`matches`, which routers included with `include_router` answer too)."""
    routes = request.app.router.routes
    return [
        m
        for m in HTTP_METHODS
        if any(route.matches({**request.scope, "method": m})[0] is Match.FULL for route in routes)
    ]


def _http_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, StarletteHTTPException)
    codes = {404: "not_found", 405: "method_not_allowed"}
    message = exc.detail if isinstance(exc.detail, str) else "request failed"
    headers = dict(exc.headers) if exc.headers else {}
    if exc.status_code == 404 and message == "Not Found":
        message = "no such endpoint; see /docs or openapi.json"
    if exc.status_code == 405:
        headers["Allow"] = ", ".join(allowed_methods(request))
        message = f"{request.method} is not allowed here; use {headers['Allow']}"
    return error_response(exc.status_code, codes.get(exc.status_code, "http_error"), message, headers or None)


def _unexpected(request: Request, exc: Exception) -> Response:
    logger.exception("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
    return error_response(500, "internal", "internal error; the server log has the details")


def _client_gone(_: Request, __: Exception) -> Response:
    return error_response(499, "client_closed", "client disconnected")  # nginx's code; nobody reads it


def install(app: FastAPI) -> None:
    app.add_exception_handler(errors.ClientGone, _client_gone)
    app.add_exception_handler(ClientDisconnect, _client_gone)  # hung up mid-body: not an error of ours
    app.add_exception_handler(errors.DomainError, _service_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(Exception, _unexpected)
