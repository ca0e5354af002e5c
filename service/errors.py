"""Domain exceptions. They know nothing of HTTP; service/http_errors.py maps them to status codes."""

from __future__ import annotations


class ServiceError(Exception):
    """Base class: `code` is a stable machine-readable string, the message says what to fix."""

    code = "error"

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class BadImage(ServiceError):
    code = "bad_image"


class UnsupportedImage(ServiceError):
    code = "unsupported_image"


class ImageTooLarge(ServiceError):
    code = "image_too_large"


class PayloadTooLarge(ServiceError):
    code = "payload_too_large"


class UnsupportedMediaType(ServiceError):
    code = "unsupported_media_type"


class TooManyPairs(ServiceError):
    code = "too_many_pairs"


class UnknownSensor(ServiceError):
    """A request names a tactile sensor the model holds no no-contact frame for."""

    code = "unknown_sensor"


class NoSensorFrame(UnknownSensor):
    """GET /model/sensors/{name} of a sensor the model holds no frame for (a path: 404)."""


class BadTensor(ServiceError):
    code = "bad_tensor"


class QueueFull(ServiceError):
    code = "queue_full"

    def __init__(self, message: str, retry_after_s: float = 1.0) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s


class DeadlineExceeded(ServiceError):
    code = "deadline_exceeded"


class NotReady(ServiceError):
    code = "not_ready"


class EngineFailed(ServiceError):
    code = "engine_failed"


class EngineTimeout(EngineFailed):
    """The engine call of a batch did not return within the watchdog's time."""

    code = "engine_timeout"


class ServerBusy(ServiceError):
    """The memory budget for request bodies in flight has no room for this one now."""

    code = "server_busy"


class RequestTimeout(ServiceError):
    """The request body did not arrive within the body-read timeout."""

    code = "request_timeout"


class StorageFull(ServiceError):
    """The disk is full (ENOSPC, EDQUOT): a persistent write was abandoned, the old file kept."""

    code = "insufficient_storage"


class InvalidRequest(ServiceError):
    """The request does not match the schema (422), found after the schema's own pass: a long image
    string that is not base64, a multipart field of the wrong type."""

    code = "invalid_request"


class ReferenceConflict(ServiceError):
    code = "reference_conflict"


class GalleryUnavailable(ServiceError):
    """The shared gallery's database cannot be reached; predictions go on with what is known."""

    code = "gallery_unavailable"


class UnknownReference(ServiceError):
    code = "unknown_reference"


class UnknownModel(ServiceError):
    code = "unknown_model"


class Unauthorized(ServiceError):
    code = "unauthorized"


class Forbidden(ServiceError):
    code = "forbidden"


class ClientGone(Exception):
    """The client disconnected before its request was dispatched; nobody reads the answer."""


class BundleError(ServiceError):
    """A model bundle is malformed: the message names the file and the field."""

    code = "bad_bundle"
