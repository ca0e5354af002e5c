"""Tactile sensors' no-contact frames: what a bundle fed difference frames subtracts.

A GelSight-type sensor's frame is its own background (gel colour, LED illumination, vignette) plus
the contact's signal. A model trained on frame - no-contact frame (`train --tactile-reference`)
sees only the signal, so a second sensor of the same kind needs only its own no-contact frame,
captured with nothing touching the gel, to be served. The bundle holds the frames it was exported
with (`sensors/<name>.png`, listed in the manifest's `preprocess.tactile_reference`); the folder
that VITAPES_SENSOR_FRAMES names adds more (`<name>.png` or `.jpg`), or replaces a bundled one with
that unit's own (`Bundle.with_sensor_frames`). A request picks one by the pair's `sensor` field; none
picks the training sensor's.
"""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np

from vitapes_bundle.errors import BundleError, DomainError
from vitapes_bundle.preprocess import InputSpec, load_rgb

SENSOR_NAME_PATTERN = r"^[A-Za-z0-9._-]{1,64}$"
FRAME_SUFFIXES = (".png", ".jpg", ".jpeg")


def load_frame(path: Path, spec: InputSpec) -> np.ndarray:
    """A no-contact frame file -> (H, W, 3) uint8 RGB at the spec's size, decoded as the spec decodes
    tactile frames, so the subtraction cancels the sensor's background exactly."""
    try:
        return load_rgb(path.read_bytes(), spec)
    except OSError as exc:
        raise BundleError(f"{path}: cannot read the sensor frame ({exc.strerror})") from None
    except DomainError as exc:
        raise BundleError(f"{path}: not a usable sensor frame: {exc.message}") from None


def encode_frame(frame: np.ndarray) -> bytes:
    """(H, W, 3) uint8 RGB -> PNG bytes, which decode back to the same array (lossless)."""
    ok, png = cv2.imencode(".png", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError("could not encode the frame as PNG")
    return png.tobytes()


def frame_files(folder: Path) -> list[Path]:
    """The `<name>.png|.jpg|.jpeg` files in `folder`, sorted; their stems are the sensors' names."""
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in FRAME_SUFFIXES) if folder.is_dir() else []


def frames_in(folder: Path, spec: InputSpec) -> dict[str, np.ndarray]:
    """Every `<name>.png|.jpg` in `folder`, by sensor name (the file's stem)."""
    if not folder.is_dir():
        raise BundleError(f"VITAPES_SENSOR_FRAMES={folder}: not a folder")
    frames = {}
    for path in frame_files(folder):
        if not re.fullmatch(SENSOR_NAME_PATTERN, path.stem):
            raise BundleError(f"{path}: a sensor's name (the file's stem) must match {SENSOR_NAME_PATTERN}")
        frames[path.stem] = load_frame(path, spec)
    if not frames:
        raise BundleError(f"VITAPES_SENSOR_FRAMES={folder}: holds no .png or .jpg no-contact frame")
    return frames
