"""Frames prepared by the client: each image decoded and resized as the served model declares, by
the server's own code (vitapes_bundle.preprocess), and sent at the model's input size as PNG.

The server then decodes a small lossless PNG instead of the camera's JPEG and the sensor's PNG at
full size, and does not resize (docs/api.md, "Frames prepared by the client"): the pixels it
computes on are the ones it would have made itself, so the answers are the same. It needs OpenCV
and vitapes_bundle, which the full distribution (vitapes-serving) has and the light client does
not: `VitapesClient(prepare=None)` prepares exactly where they can be imported.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from service.client.bodies import read_image
from service.client.values import Image, Pair


def available() -> bool:
    """Whether this environment can prepare frames (OpenCV and vitapes_bundle importable)."""
    return all(importlib.util.find_spec(name) is not None for name in ("cv2", "vitapes_bundle"))


def wanted(prepare: bool | None) -> bool:
    """A client's `prepare` setting: True and False as given; None, where this environment can."""
    if prepare and not available():
        raise ValueError("prepare=True needs OpenCV and vitapes_bundle: install vitapes-serving, not vitapes-client")
    return available() if prepare is None else prepare


@dataclass(frozen=True)
class Preparer:
    """Prepares pairs for one served model, from its GET /model answer."""

    specs: dict[str, Any]  # by image field: vitapes_bundle.preprocess.InputSpec

    @classmethod
    def of(cls, model: dict[str, Any]) -> Preparer:
        from vitapes_bundle.preprocess import InputSpec  # the full distribution's (module docstring)

        preprocess = model["preprocess"]
        return cls(
            {
                field: InputSpec(
                    tuple(entry["size"]),
                    tuple(entry["mean"]),
                    tuple(entry["std"]),
                    preprocess["decode"],
                    preprocess["resize"],
                )
                for field, entry in model["inputs"].items()
                if entry is not None
            }
        )

    def image(self, image: Image, field: str) -> bytes:
        from vitapes_bundle.preprocess import prepare_png

        return prepare_png(read_image(image), self.specs[field])

    def pair(self, pair: Pair) -> Pair:
        """`pair` with every image prepared (a tactile_b only for a model that takes one)."""
        tactile_b = pair.tactile_b
        if tactile_b is not None and "tactile_b" in self.specs:
            tactile_b = self.image(tactile_b, "tactile_b")
        return Pair(self.image(pair.visual, "visual"), self.image(pair.tactile, "tactile"), tactile_b, pair.sensor)

    def pairs(self, pairs: Sequence[Pair]) -> list[Pair] | None:
        """Every pair prepared; None when one of its images cannot be (not an image, too large...):
        the request then goes as it is, and the server's answer names the pair and the image."""
        from vitapes_bundle.errors import DomainError

        try:
            return [self.pair(p) for p in pairs]
        except (DomainError, OSError):
            return None


# A swap between reading GET /model and the request may change the input size: the server answers
# 400 not_prepared, and the client reads /model again and prepares once more.
NOT_PREPARED = "not_prepared"


def unknown_to_server(exc: Exception) -> bool:
    """Whether an answer is a server from before `prepared` refusing the field (its schema forbids
    fields it does not know): the client then sends as it is, to that server from then on."""
    code, message = getattr(exc, "code", None), str(getattr(exc, "message", ""))
    return code == "invalid_request" and "prepared" in message
