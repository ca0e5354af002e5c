"""ObjectFolder Real layout: `<obj_idx>/tactile_data/<trial>/0/gelsight/*.png`; the object is the class.

Each trial's `0/` folder holds the GelSight frames under `gelsight/` and the camera's frames of the
same touch under `cam/` (paired by sorted order; a trial without camera frames is an error naming
it). Class names are the object folder names (numeric ids sort numerically). Split: a stable hash
of `<obj>/<trial>` puts about 20% of each object's trials in test, so every object is in both.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from model_export.data.pairs import DataError, PairSet, held_out, load_file_image

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def _frames(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES) if folder.is_dir() else []


def _objects(root: Path) -> list[Path]:
    objs = [p for p in root.iterdir() if (p / "tactile_data").is_dir()]
    if not objs:
        raise DataError(f"{root}: no <obj_idx>/tactile_data/ folders (the ObjectFolder Real layout)")
    return sorted(objs, key=lambda p: (0, int(p.name), "") if p.name.isdigit() else (1, 0, p.name))


def load(root: Path, split: str, size: tuple[int, int]) -> PairSet:
    objects = _objects(root)
    names = [p.name for p in objects]
    ids, groups, visual, tactile, labels = [], [], [], [], []
    for cls, obj in enumerate(objects):
        for trial in sorted(p for p in (obj / "tactile_data").iterdir() if p.is_dir()):
            touch = trial / "0"
            gel, cam = _frames(touch / "gelsight"), _frames(touch / "cam")
            if not gel:
                raise DataError(f"{touch / 'gelsight'}: no .png/.jpg GelSight frames")
            if len(cam) != len(gel):
                raise DataError(
                    f"{touch / 'cam'}: {len(cam)} camera frames for {len(gel)} GelSight frames; "
                    "want one per GelSight frame"
                )
            if held_out(f"{obj.name}/{trial.name}") != (split == "test"):
                continue
            for g, c in zip(gel, cam, strict=True):
                ids.append(f"{obj.name}/{trial.name}/{g.name}")
                groups.append(f"{obj.name}/{trial.name}")
                tactile.append(load_file_image(g, size))
                visual.append(load_file_image(c, size))
                labels.append(cls)
    if not ids:
        raise DataError(f"{root}: the {split} split holds no frames")
    return PairSet(
        ids, groups, np.stack(visual), np.stack(tactile), {"object": np.array(labels, np.int64)}, {"object": names}
    )
