"""A sensor_msgs image as the encoded file /predict takes: sensor_msgs/Image (rgb8, bgr8, rgba8,
bgra8, mono8) as a PNG written here (lossless: the server sees the message's pixels, alpha
dropped), sensor_msgs/CompressedImage (JPEG, PNG) as it is. Anything else raises RecordingError
naming the topic and what it holds."""

from __future__ import annotations

import struct
import zlib
from typing import Any

import numpy as np

from service.client.recordings import RecordingError

__all__ = ["COMPRESSED", "RAW", "RAW_ENCODINGS", "check_image", "encoded_image", "png"]

RAW = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
# encoding -> (channels in the message, the RGB order of those channels; None: gray)
RAW_ENCODINGS: dict[str, tuple[int, tuple[int, int, int] | None]] = {
    "rgb8": (3, (0, 1, 2)),
    "bgr8": (3, (2, 1, 0)),
    "rgba8": (4, (0, 1, 2)),
    "bgra8": (4, (2, 1, 0)),
    "mono8": (1, None),
}
MAGIC = {b"\xff\xd8\xff": "JPEG", b"\x89PNG\r\n\x1a\n": "PNG"}
PNG_LEVEL = 1  # zlib's fastest: a 640x480 frame in a few ms; the bytes only cross to the server


def check_image(msgtype: str, msg: Any, topic: str) -> None:
    """RecordingError unless `msg` is an image `encoded_image` can send; cheap: no pixel is read."""
    if msgtype == COMPRESSED:
        _compressed(msg, topic)
    else:
        _raw_layout(msg, topic)


def encoded_image(msgtype: str, msg: Any, topic: str) -> bytes:
    """The file /predict takes for `msg`, a deserialised message of `msgtype` read on `topic`."""
    if msgtype == COMPRESSED:
        return _compressed(msg, topic)
    height, width, step, channels, order = _raw_layout(msg, topic)
    data = np.frombuffer(memoryview(msg.data), np.uint8)
    pixels = data[: step * height].reshape(height, step)[:, : width * channels].reshape(height, width, channels)
    return png(pixels[..., list(order)] if order is not None else pixels[..., 0])


def _compressed(msg: Any, topic: str) -> bytes:
    data = bytes(msg.data)
    if not any(data.startswith(magic) for magic in MAGIC):
        raise RecordingError(
            f"{topic}: a sensor_msgs/CompressedImage of format {msg.format!r} that is neither JPEG nor PNG "
            f"(it starts {data[:8]!r}); predict-recording reads JPEG and PNG"
        )
    return data


def _raw_layout(msg: Any, topic: str) -> tuple[int, int, int, int, tuple[int, int, int] | None]:
    """height, width, step, channels and RGB order of a sensor_msgs/Image, checked."""
    encoding, height, width, step = str(msg.encoding), int(msg.height), int(msg.width), int(msg.step)
    if encoding not in RAW_ENCODINGS:
        raise RecordingError(
            f"{topic}: sensor_msgs/Image encoding {encoding!r} is not one predict-recording reads "
            f"({', '.join(RAW_ENCODINGS)})"
        )
    channels, order = RAW_ENCODINGS[encoding]
    size = len(msg.data)
    if height < 1 or width < 1 or step < width * channels or size < step * height:
        raise RecordingError(
            f"{topic}: a sensor_msgs/Image of {width}x{height} {encoding} with step {step} holds "
            f"{size} bytes, fewer than its size says"
        )
    return height, width, step, channels, order


def png(pixels: np.ndarray) -> bytes:
    """A PNG of (H, W, 3) RGB or (H, W) gray uint8 pixels: the rows unfiltered, deflated."""
    height, width = pixels.shape[:2]
    color = 2 if pixels.ndim == 3 else 0
    rows = np.zeros((height, 1 + pixels[0].size), np.uint8)  # a filter byte (0: none) before each row
    rows[:, 1:] = pixels.reshape(height, -1)
    header = struct.pack(">IIBBBBB", width, height, 8, color, 0, 0, 0)
    return b"".join(
        (
            b"\x89PNG\r\n\x1a\n",
            _chunk(b"IHDR", header),
            _chunk(b"IDAT", zlib.compress(rows.tobytes(), PNG_LEVEL)),
            _chunk(b"IEND"),
        )
    )


def _chunk(kind: bytes, body: bytes = b"") -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
