"""Domain exceptions of the service. They know nothing of HTTP; service/api/http_errors.py maps
them to status codes. The format's own (a bad image, an unknown sensor, a malformed bundle) live in
vitapes_bundle.errors and are named here too, so that the service has one place to import them from."""

from __future__ import annotations

from vitapes_bundle.errors import (
    BadImage,
    BundleError,
    DomainError,
    ImageTooLarge,
    UnknownSensor,
    UnsupportedImage,
)

__all__ = [
    "BadImage",
    "BadTensor",
    "BundleError",
    "ClientGone",
    "DeadlineExceeded",
    "DomainError",
    "EngineFailed",
    "EngineTimeout",
    "Forbidden",
    "GalleryUnavailable",
    "ImageTooLarge",
    "InvalidRequest",
    "LoadFailed",
    "NoSensorFrame",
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


class ClientGone(Exception):
    """The client disconnected before its request was dispatched; nobody reads the answer."""
