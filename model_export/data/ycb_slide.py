"""YCB-Slide layout (DIGIT): `real/<obj>/dataset_{0..4}/frames/frame_0000000.jpg` + `synced_data.npy`.

The object is the class. YCB-Slide has no camera: the `PairSet` has `visual=None` (the trainer and
evaluator feed mid-grey frames, so a bundle for it is trained with `--modalities tactile`). Each
`dataset_k` must hold `synced_data.npy` (the poses synced to the frames; checked to be an .npy
file). Split: `dataset_4` of every object is the test split, the others train.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from model_export.data.pairs import DataError, PairSet, load_file_image

TEST_RUN = "dataset_4"


def _check_synced(path: Path) -> None:
    if not path.is_file():
        raise DataError(f"{path}: missing (every YCB-Slide run has its synced_data.npy)")
    with path.open("rb") as f:
        try:
            np.lib.format.read_magic(f)
        except ValueError as exc:
            raise DataError(f"{path}: not an .npy file ({exc})") from exc


def load(root: Path, split: str, size: tuple[int, int]) -> PairSet:
    real = root / "real"
    objects = sorted(p for p in real.iterdir() if p.is_dir() and any(p.glob("dataset_*")))
    if not objects:
        raise DataError(f"{real}: no <obj>/dataset_*/ folders (the YCB-Slide layout)")
    ids, groups, tactile, labels = [], [], [], []
    for cls, obj in enumerate(objects):
        for run in sorted(p for p in obj.glob("dataset_*") if p.is_dir()):
            _check_synced(run / "synced_data.npy")
            frames = sorted((run / "frames").glob("frame_*.jpg"))
            if not frames:
                raise DataError(f"{run / 'frames'}: no frame_*.jpg DIGIT frames")
            if (run.name == TEST_RUN) != (split == "test"):
                continue
            for frame in frames:
                ids.append(f"{obj.name}/{run.name}/{frame.name}")
                groups.append(f"{obj.name}/{run.name}")
                tactile.append(load_file_image(frame, size))
                labels.append(cls)
    if not ids:
        raise DataError(f"{real}: the {split} split holds no frames")
    return PairSet(
        ids,
        groups,
        None,
        np.stack(tactile),
        {"object": np.array(labels, np.int64)},
        {"object": [p.name for p in objects]},
    )
