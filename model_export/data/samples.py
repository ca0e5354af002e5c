"""What the trainer and the evaluator consume, whatever the data set's layout: a `PairSet`
(model_export/data/pairs.py). `load_set` picks the loader from what the folder holds.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from model_export.data import calandra, objectfolder, tag, ycb_slide
from model_export.data.pairs import DataError, PairSet
from vitapes_bundle.preprocess import InputSpec, normalise_batch

if TYPE_CHECKING:
    from vitapes_bundle.bundle import Bundle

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
