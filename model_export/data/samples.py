"""What the trainer and the evaluator consume, whatever the data set's layout: a `PairSet`.

Every loader (`tag`, `calandra`, `objectfolder`, `ycb_slide`) turns its layout into the same thing:
uint8 RGB arrays at the model's size, integer labels per head with the heads' label names, and
the group (object or recording) of every pair, so references and splits can avoid leaking an
object. `load_set` picks the loader from what the folder holds.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from vitapes_bundle.errors import BadImage
from vitapes_bundle.preprocess import ImageLimits, InputSpec, decode_image, normalise_batch, resize_rgb

if TYPE_CHECKING:
    from vitapes_bundle.bundle import Bundle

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


Loader = Callable[[Path, str, tuple[int, int]], PairSet]


def detect(root: Path) -> str:
    """Name the layout of `root`: tag, calandra, objectfolder or ycb_slide."""
    if not root.is_dir():
        raise DataError(f"{root}: not a folder")
    if (root / "category_reference.txt").is_file():
        return "tag"
    if any(root.glob("*.h5")) or any(root.glob("*.hdf5")):
        return "calandra"
    if (root / "real").is_dir() and any((root / "real").glob("*/dataset_*")):
        return "ycb_slide"
    if any(root.glob("*/tactile_data")):
        return "objectfolder"
    raise DataError(
        f"{root}: no known layout (Touch-and-Go category_reference.txt, Calandra *.h5, "
        "ObjectFolder <obj>/tactile_data/, or YCB-Slide real/<obj>/dataset_*/)"
    )


def load_set(root: Path, split: str, size: tuple[int, int], tactile_sensors: int = 0) -> PairSet:
    """The `split` ("train" / "test") of the data set in `root`, at the model's `size`.

    tactile_sensors: for the grasp layout, 2 stacks both jaws (6 channels), 1 keeps jaw A only (the
    paper's linear-probe and zero-shot setting); 0 means the layout's own (2 for grasps, else 1)."""
    from model_export.data import calandra, objectfolder, tag, ycb_slide

    layout = detect(root)
    if layout == "calandra":
        return calandra.load(root, split, size, sensors=tactile_sensors or 2)
    if tactile_sensors > 1:
        raise DataError(f"{root}: a {layout} layout has one tactile sensor; {tactile_sensors} were asked for")
    loaders: dict[str, Loader] = {"tag": tag.load, "objectfolder": objectfolder.load, "ycb_slide": ycb_slide.load}
    data = loaders[layout](root, split, size)
    data.sensor = data_sensor(root)
    return data


def data_sensor(root: Path) -> str | None:
    """The sensor a synthetic data set was rendered for (its synth.json), else None (not said)."""
    meta = root / "synth.json"
    return str(json.loads(meta.read_text())["sensor"]) if meta.is_file() else None


def data_is_located(root: Path) -> bool:
    """Whether a synthetic data set ties a camera location to a tactile location
    (`synth --located-touch`; its synth.json)."""
    meta = root / "synth.json"
    return bool(json.loads(meta.read_text()).get("located_touch", False)) if meta.is_file() else False


def tactile_spec_of(bundle: Bundle, sensor: str | None) -> InputSpec:
    """How `bundle` preprocesses tactile frames of `sensor` (a PairSet's, or `data_sensor`'s): for a
    model fed difference frames, against that sensor's no-contact frame (the training sensor's
    where the data names none); else as they are, whatever the sensor."""
    if bundle.manifest.preprocess.tactile_reference is None:
        return bundle.tactile_spec
    return bundle.tactile_spec_for(sensor)


def normalise_stacked(imgs: np.ndarray, spec: InputSpec) -> np.ndarray:
    """(B, H, W, 3k) uint8, k sensors stacked -> (B, 3k, H, W) float32, each sensor's frame by `spec`.

    The service does the same per image and concatenates (a pair's `tactile` then `tactile_b`)."""
    return np.concatenate(
        [normalise_batch(np.ascontiguousarray(imgs[..., c : c + 3]), spec) for c in range(0, imgs.shape[-1], 3)], axis=1
    )
