"""The request being served, as a context variable: its id (X-Request-ID, echoed on every answer
and named in each log line of the request) and what its access-log line reports.

The middleware opens one per HTTP request; the request path fills in the model, the pairs and the
timings as they become known. asyncio tasks and `asyncio.to_thread` carry the context along, so a
log line written while decoding or searching the gallery names the request too.
"""

from __future__ import annotations

import contextvars
import logging
import re
import uuid
from dataclasses import dataclass

REQUEST_ID_HEADER = "x-request-id"
REQUEST_ID_PATTERN = re.compile(r"^[A-Za-z0-9._:-]{1,128}$")


@dataclass
class RequestContext:
    id: str
    model: str | None = None  # "name:version" of the model that computed the answer
    pairs: int = 0
    queue_ms: float | None = None
    inference_ms: float | None = None
    parse_cpu_s: float = 0.0  # the body's JSON and base64 parsing (service/api/offload.py's run_sized)


_CURRENT: contextvars.ContextVar[RequestContext | None] = contextvars.ContextVar("vitapes_request", default=None)


def request_id_from(header: bytes | None) -> str:
    """The client's X-Request-ID when it is 1-128 characters of letters, digits and `._:-` (so it is
    safe in a log line and a header), else a new one."""
    if header is not None:
        text = header.decode("latin-1")
        if REQUEST_ID_PATTERN.match(text):
            return text
    return uuid.uuid4().hex


def begin(request_id: str) -> tuple[RequestContext, contextvars.Token[RequestContext | None]]:
    context = RequestContext(request_id)
    return context, _CURRENT.set(context)


def end(token: contextvars.Token[RequestContext | None]) -> None:
    _CURRENT.reset(token)


def current() -> RequestContext | None:
    return _CURRENT.get()


class RequestIdFilter(logging.Filter):
    """Gives every record `request_id`: the current request's, or "-" outside one."""

    def filter(self, record: logging.LogRecord) -> bool:
        context = _CURRENT.get()
        record.request_id = context.id if context else "-"
        return True
