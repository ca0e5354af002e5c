"""The one access-log line per request, whatever its transport (an HTTP request, a gRPC call, a
stream's frame).

Answered requests log as "vitapes.access", which the server's rate limit allows more of; error
answers as "vitapes.access.error", limited like any other message, so that a storm of bad requests
cannot flood the log through them.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

from service.serving.request_context import RequestContext

access_logger = logging.getLogger("vitapes.access")
error_access_logger = logging.getLogger("vitapes.access.error")


@dataclass
class Exchange:
    """What an answered request moved: its status (HTTP's; a stream frame's as HTTP would answer
    it) and the bytes in and out."""

    status: int = 500
    bytes_in: int = 0
    bytes_out: int = 0


def log_access(method: str, path: str, exchange: Exchange, context: RequestContext, started: float) -> None:
    """One line per request (`started`: its time.monotonic() at arrival); under JSON logging its
    fields are the record's own (`access`)."""
    fields = {
        "method": method,
        "path": path,
        "status": exchange.status,
        "model": context.model,
        "pairs": context.pairs,
        "bytes_in": exchange.bytes_in,
        "bytes_out": exchange.bytes_out,
        "queue_ms": context.queue_ms,
        "engine_ms": context.inference_ms,
        "total_ms": round((time.monotonic() - started) * 1000, 3),
        "request_id": context.id,
    }
    (access_logger if exchange.status < 400 else error_access_logger).info(
        "%s %s %s model=%s pairs=%d in=%d out=%d queue_ms=%s engine_ms=%s total_ms=%s",
        *(fields[k] for k in ("method", "path", "status", "model", "pairs", "bytes_in", "bytes_out")),
        fields["queue_ms"],
        fields["engine_ms"],
        fields["total_ms"],
        extra={"access": fields},
    )
