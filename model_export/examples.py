"""A few small, real image pairs to send to a fresh server: `python -m model_export examples --out examples`.

Each pair is a folder `<name>/` with `visual.jpg` (camera frame) and `tactile.png` (GelSight frame),
plus `index.json` describing where each came from. Two kinds:

- `synth-*`: a camera frame and a GelSight frame from the project's generator (model_export.synth);
- `taxim-*`: a generator camera frame with a genuine GelSight frame shipped by the `taxim` package
  (its calibration data pack: real presses of the sensor, no camera frames exist for them);
- `*-mini`: a generator pair whose touch the GelSight Mini renders (its index entry names the
  `sensor`, which a request sends for a model fed difference frames).

Frames are downsized to 320x240 (the model resizes to 224x224 anyway) so that all pairs together
stay a few hundred KB. Same command, same files.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from model_export.materials import CATEGORIES
from model_export.synth import generate, real_frames

SIZE = (320, 240)  # (width, height) of every example image
JPEG_QUALITY = 85
SEED = 11
SYNTH_PAIRS = 3
TAXIM_FRAMES = (3, 7)  # press frames of taxim's gelsight data pack (frame 0 is the no-contact background)
MINI_OF = "Glass"  # the synth pair whose touch is also rendered by the GelSight Mini


def _small(img_bgr: np.ndarray) -> np.ndarray:
    return cv2.resize(img_bgr, SIZE, interpolation=cv2.INTER_AREA)


def _write_pair(out: Path, name: str, visual: np.ndarray, tactile: np.ndarray) -> None:
    folder = out / name
    folder.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(folder / "visual.jpg"), _small(visual), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    cv2.imwrite(str(folder / "tactile.png"), _small(tactile), [cv2.IMWRITE_PNG_COMPRESSION, 9])


def _synth_pairs(work: Path, sensor: str = "gelsight") -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(category, visual, tactile) of generator pairs, one per category, first categories first."""
    generate(
        work, n=SYNTH_PAIRS * 2, seed=SEED, sensor=sensor, contacts=1, test_fraction=0.0, workers=1, progress=False
    )
    chosen: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for line in (work / "train.txt").read_text().splitlines():
        rel, material = line.rsplit(",", 1)
        category = CATEGORIES[int(material)][0]
        session, frame = rel.split("/", 1)  # frame: "<id>.jpg"
        if category in chosen:
            continue
        visual = cv2.imread(str(work / session / "video_frame" / frame))
        tactile = cv2.imread(str(work / session / "gelsight_frame" / frame))
        chosen[category] = (visual, tactile)
    return [(c, v, t) for c, (v, t) in list(chosen.items())[:SYNTH_PAIRS]]


def make_examples(out: Path) -> list[dict[str, Any]]:
    """Write the example pairs and `index.json` under `out` (replacing earlier ones); returns the index."""
    index: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        synth = _synth_pairs(Path(tmp) / "gelsight")
        mini = {c: (v, t) for c, v, t in _synth_pairs(Path(tmp) / "mini", "gelsight_mini")}
    for old in out.glob("*/visual.jpg"):
        shutil.rmtree(old.parent)
    for category, visual, tactile in synth:
        name = f"synth-{category.lower().replace(' ', '-')}"
        _write_pair(out, name, visual, tactile)
        index.append(
            {
                "name": name,
                "label": category,
                "visual": "generator (model_export.synth)",
                "tactile": "generator (model_export.synth), GelSight",
            }
        )
    frames = real_frames("gelsight")
    for k, frame in enumerate(TAXIM_FRAMES):
        category, visual, _ = synth[k % len(synth)]
        name = f"taxim-press-{frame}"
        _write_pair(out, name, visual, frames[frame])
        index.append(
            {
                "name": name,
                "label": None,
                "visual": f"generator (model_export.synth), the camera frame of synth-"
                f"{category.lower().replace(' ', '-')}",
                "tactile": f"genuine GelSight frame {frame} of taxim's calib/gelsight/dataPack.npz",
            }
        )
    name = f"synth-{MINI_OF.lower()}-mini"
    _write_pair(out, name, *mini[MINI_OF])
    index.append(
        {
            "name": name,
            "label": MINI_OF,
            "visual": "generator (model_export.synth)",
            "tactile": f"generator (model_export.synth), GelSight Mini: the same touch as synth-{MINI_OF.lower()}",
            "sensor": "gelsight_mini",
        }
    )
    for entry in index:
        entry.update({"files": {"visual": f"{entry['name']}/visual.jpg", "tactile": f"{entry['name']}/tactile.png"}})
    (out / "index.json").write_text(json.dumps(index, indent=2) + "\n")
    return index
