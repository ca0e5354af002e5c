"""The `PairSet` every loader returns, and what the loaders share to make one.

Every loader (`tag`, `calandra`, `objectfolder`, `ycb_slide`) turns its layout into the same thing:
uint8 RGB arrays at the model's size, integer labels per head with the heads' label names, and
the group (object or recording) of every pair, so references and splits can avoid leaking an
object. Images decode through the service's own decoding (vitapes_bundle.preprocess).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vitapes_bundle.errors import BadImage
from vitapes_bundle.preprocess import ImageLimits, decode_image, resize_rgb

LIMITS = ImageLimits(max_bytes=64 * 1024 * 1024, max_pixels=100_000_000)


class DataError(ValueError):
    """A data file that is missing, unknown or malformed; the message names the file and the fault."""


@dataclass
class PairSet:
    ids: list[str]  # one per pair, unique within the set
    groups: list[str]  # the object / recording of each pair
    visual: np.ndarray | None  # (N, H, W, 3) uint8 RGB; None where the layout has no camera (YCB-Slide)
    tactile: np.ndarray  # (N, H, W, 3 * sensors) uint8 RGB; two sensors stacked channel-wise (A then B)
    labels: dict[str, np.ndarray]  # head -> (N,) int64
    label_names: dict[str, list[str]]  # head -> names by label index
    sensor: str | None = None  # the tactile sensor, where the data says (synth.json); see tactile_spec_of

    def __post_init__(self) -> None:
        n = len(self.ids)
        if len(self.groups) != n or len(self.tactile) != n or (self.visual is not None and len(self.visual) != n):
            raise ValueError("every array of a PairSet needs one row per id")
        for head, y in self.labels.items():
            if len(y) != n:
                raise ValueError(f"labels of head {head!r} need one entry per id")

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def tactile_channels(self) -> int:
        return int(self.tactile.shape[-1])

    def subset(self, index: np.ndarray) -> PairSet:
        return PairSet(
            [self.ids[i] for i in index],
            [self.groups[i] for i in index],
            None if self.visual is None else self.visual[index],
            self.tactile[index],
            {k: v[index] for k, v in self.labels.items()},
            self.label_names,
            self.sensor,
        )

    def visual_or_blank(self) -> np.ndarray:
        """The camera frames, or mid-grey frames where the layout has none."""
        if self.visual is not None:
            return self.visual
        return np.full((*self.tactile.shape[:3], 3), 128, np.uint8)


def decode_bytes(data: bytes, size: tuple[int, int], where: str) -> np.ndarray:
    """Encoded image bytes -> (H, W, 3) uint8 RGB at `size`, via the service's decode; errors name `where`."""
    try:
        return resize_rgb(decode_image(data, LIMITS), size)
    except BadImage as exc:
        raise DataError(f"{where}: not a readable image ({exc})") from exc


def load_file_image(path: Path, size: tuple[int, int]) -> np.ndarray:
    if not path.is_file():
        raise DataError(f"{path}: image not found")
    return decode_bytes(path.read_bytes(), size, str(path))


def held_out(key: str, test_fraction: float = 0.2) -> bool:
    """A stable pseudo-random split for layouts without split files: True for the test share."""
    digest = int(hashlib.sha1(key.encode()).hexdigest()[:8], 16)
    return digest / 0xFFFFFFFF < test_fraction
