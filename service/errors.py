"""Domain exceptions of the service, and the one table of how each is answered.

The exceptions know nothing of a transport. `ANSWERS` says, for each, the HTTP status, the gRPC
status code (by its name, so this module needs no grpc) and whether a retry later may succeed;
the HTTP handlers (service/api/http_errors.py), the gRPC servicer and the streams' error frames all
read it, so an error answers alike on every transport. The format's own (a bad image, an unknown
sensor, a malformed bundle) live in vitapes_bundle.errors and are named here too, so that the
service has one place to import them from."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from vitapes_bundle.errors import (
    BadImage,
    BundleError,
    DomainError,
    ImageTooLarge,
    NotPrepared,
    UnknownSensor,
    UnsupportedImage,
)

__all__ = [
    "ANSWERS",
    "INTERNAL",
    "BadImage",
    "BadTensor",
    "BundleError",
    "ClientGone",
    "DeadlineExceeded",
    "DomainError",
    "ErrorAnswer",
    "EngineFailed",
    "EngineTimeout",
    "Forbidden",
    "GalleryUnavailable",
    "ImageTooLarge",
    "Internal",
    "InvalidRequest",
    "LoadFailed",
    "NoSensorFrame",
    "NotPrepared",
    "NotReady",
    "PayloadTooLarge",
    "QueueFull",
    "ReferenceConflict",
    "RequestTimeout",
    "ServerBusy",
    "StorageFull",
    "TooManyPairs",
    "Unauthorized",
    "UnknownModel",
    "UnknownReference",
    "UnknownSensor",
    "UnsupportedImage",
    "UnsupportedMediaType",
    "UnsupportedRequest",
    "answer_of",
    "invalid",
]


class PayloadTooLarge(DomainError):
    code = "payload_too_large"


class UnsupportedMediaType(DomainError):
    code = "unsupported_media_type"


class TooManyPairs(DomainError):
    code = "too_many_pairs"


class NoSensorFrame(UnknownSensor):
    """GET /model/sensors/{name} of a sensor the model holds no frame for (a path: 404)."""


class BadTensor(DomainError):
    code = "bad_tensor"


class LoadFailed(DomainError):
    """A model's new version could not be loaded; the version served before (if any) still is."""

    code = "load_failed"


class UnsupportedRequest(DomainError):
    """A repository load or unload asked for what this server does not do (a body that is not a
    JSON object, a Triton parameter such as a config override or an uploaded file): refused rather
    than ignored, so that a client never believes it was done. Nothing was loaded or unloaded."""

    code = "unsupported_request"


class QueueFull(DomainError):
    code = "queue_full"

    def __init__(self, message: str, retry_after_s: float = 1.0) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s


class DeadlineExceeded(DomainError):
    code = "deadline_exceeded"


class NotReady(DomainError):
    code = "not_ready"


class EngineFailed(DomainError):
    code = "engine_failed"


class EngineTimeout(EngineFailed):
    """The engine call of a batch did not return within the watchdog's time."""

    code = "engine_timeout"


class ServerBusy(DomainError):
    """The memory budget for request bodies in flight has no room for this one now."""

    code = "server_busy"


class RequestTimeout(DomainError):
    """The request body did not arrive within the body-read timeout."""

    code = "request_timeout"


class StorageFull(DomainError):
    """The disk is full (ENOSPC, EDQUOT): a persistent write was abandoned, the old file kept."""

    code = "insufficient_storage"


class InvalidRequest(DomainError):
    """The request does not match the schema (422), found after the schema's own pass: a long image
    string that is not base64, a multipart field of the wrong type."""

    code = "invalid_request"


class ReferenceConflict(DomainError):
    code = "reference_conflict"


class GalleryUnavailable(DomainError):
    """The shared gallery's database cannot be reached; predictions go on with what is known."""

    code = "gallery_unavailable"


class UnknownReference(DomainError):
    code = "unknown_reference"


class UnknownModel(DomainError):
    code = "unknown_model"


class Unauthorized(DomainError):
    code = "unauthorized"


class Forbidden(DomainError):
    code = "forbidden"


class Internal(DomainError):
    """The server failed on a request (a bug or a broken engine): its log has the traceback; the
    client is told only this."""

    code = "internal"

    def __init__(self, message: str = "internal error; the server log has the details") -> None:
        super().__init__(message)


class ClientGone(Exception):
    """The client disconnected before its request was dispatched; nobody reads the answer."""


def invalid(problems: Iterable[Mapping[str, Any]]) -> InvalidRequest:
    """A schema violation in words, from pydantic-style problems ({"loc": (...), "msg": "..."}):
    where, and what is wrong, for the first few. "body" in a location goes unsaid."""
    parts = []
    for problem in list(problems)[:5]:
        loc = ".".join(str(p) for p in problem.get("loc", ()) if p != "body") or "body"
        parts.append(f"{loc}: {problem.get('msg', 'invalid')}")
    return InvalidRequest("; ".join(parts) or "the request is invalid")


@dataclass(frozen=True)
class ErrorAnswer:
    """How one kind of error is answered. `grpc`: a grpc.StatusCode's name. `retry`: a later
    try may succeed (HTTP says Retry-After). `logged`: the server's own failure, worth an error
    line in its log (a client's mistake or an overload is not)."""

    http: int
    grpc: str
    retry: bool = False
    logged: bool = False


INTERNAL = ErrorAnswer(500, "INTERNAL", logged=True)

# The first entry a raised error is an instance of answers it: a subclass before its base.
ANSWERS: dict[type[DomainError], ErrorAnswer] = {
    BadImage: ErrorAnswer(400, "INVALID_ARGUMENT"),
    NotPrepared: ErrorAnswer(400, "INVALID_ARGUMENT"),  # as bad_image: the body matched the schema
    BadTensor: ErrorAnswer(400, "INVALID_ARGUMENT"),
    LoadFailed: ErrorAnswer(400, "INVALID_ARGUMENT"),  # as Triton answers a failed load
    UnsupportedRequest: ErrorAnswer(400, "INVALID_ARGUMENT"),
    UnsupportedImage: ErrorAnswer(400, "INVALID_ARGUMENT"),
    ImageTooLarge: ErrorAnswer(413, "RESOURCE_EXHAUSTED"),
    TooManyPairs: ErrorAnswer(413, "RESOURCE_EXHAUSTED"),
    PayloadTooLarge: ErrorAnswer(413, "RESOURCE_EXHAUSTED"),
    UnsupportedMediaType: ErrorAnswer(415, "INVALID_ARGUMENT"),
    InvalidRequest: ErrorAnswer(422, "INVALID_ARGUMENT"),
    Unauthorized: ErrorAnswer(401, "UNAUTHENTICATED"),
    Forbidden: ErrorAnswer(403, "PERMISSION_DENIED"),
    UnknownReference: ErrorAnswer(404, "NOT_FOUND"),
    NoSensorFrame: ErrorAnswer(404, "NOT_FOUND"),
    UnknownSensor: ErrorAnswer(422, "INVALID_ARGUMENT"),  # after its subclass NoSensorFrame
    UnknownModel: ErrorAnswer(404, "NOT_FOUND"),
    ReferenceConflict: ErrorAnswer(409, "ALREADY_EXISTS"),
    RequestTimeout: ErrorAnswer(408, "DEADLINE_EXCEEDED"),
    QueueFull: ErrorAnswer(503, "UNAVAILABLE", retry=True),
    ServerBusy: ErrorAnswer(503, "UNAVAILABLE", retry=True),
    NotReady: ErrorAnswer(503, "UNAVAILABLE", retry=True),
    GalleryUnavailable: ErrorAnswer(503, "UNAVAILABLE", retry=True),
    EngineTimeout: ErrorAnswer(503, "UNAVAILABLE", retry=True, logged=True),  # before EngineFailed
    StorageFull: ErrorAnswer(507, "RESOURCE_EXHAUSTED", logged=True),
    DeadlineExceeded: ErrorAnswer(504, "DEADLINE_EXCEEDED"),
    EngineFailed: INTERNAL,
    Internal: INTERNAL,
}


def answer_of(exc: DomainError) -> ErrorAnswer:
    return next((a for cls, a in ANSWERS.items() if isinstance(exc, cls)), INTERNAL)
