"""The bundle format's exceptions: a bad image, an unknown sensor, a malformed bundle. They know
nothing of HTTP; the service maps them (with its own) to status codes in service/api/http_errors.py."""

from __future__ import annotations


class DomainError(Exception):
    """Base class of the format's and the service's errors: `code` is a stable machine-readable
    string, the message says what to fix."""

    code = "error"

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class BadImage(DomainError):
    code = "bad_image"


class UnsupportedImage(DomainError):
    code = "unsupported_image"


class ImageTooLarge(DomainError):
    code = "image_too_large"


class NotPrepared(DomainError):
    """A frame sent as prepared (`"prepared": true`) is not what a preparing client sends: an
    8-bit PNG at the model's input size (vitapes_bundle/preprocess.py's check_prepared). HTTP 400, as a
    bad image: the body matched the schema, its content is not what it says."""

    code = "not_prepared"


class UnknownSensor(DomainError):
    """A request names a tactile sensor the model holds no no-contact frame for."""

    code = "unknown_sensor"


class BundleError(DomainError):
    """A model bundle is malformed: the message names the file and the field."""

    code = "bad_bundle"
