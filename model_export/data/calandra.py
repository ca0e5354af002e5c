"""Calandra et al. (2018) grasping layout: HDF5 files holding grasps, each a dict of arrays.

A file holds either one grasp at its top level or a list of grasps as groups (`"0"`, `"1"`, ...);
a grasp has `kinectA_rgb_during` (the camera), `gelsightA_during` and `gelsightB_during` (the two
jaws), each an image either raw (H, W, 3) uint8 RGB or encoded (1-D uint8 bytes of a JPEG/PNG),
and `is_gripping` (true: the object was lifted). Sample ids are `<file>` or `<file>/<group>`.
The split comes from `train.txt` / `test.txt` (one id per line) when present, else the paper's
datapoint-wise 80/20 split (a stable hash of the id). Head `grasp`: 0 = success, 1 = failure.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

import numpy as np

from model_export.data.pairs import DataError, PairSet, decode_bytes, held_out
from model_export.heads import GRASP

CAMERA, JAW_A, JAW_B, LABEL = "kinectA_rgb_during", "gelsightA_during", "gelsightB_during", "is_gripping"
KEYS = (CAMERA, JAW_A, JAW_B, LABEL)


def _grasps(path: Path, f: Any) -> list[tuple[str, Any]]:
    """(sample id, group) of every grasp in an open file."""
    import h5py

    if LABEL in f:
        return [(path.name, f)]
    found = [(f"{path.name}/{k}", f[k]) for k in f if isinstance(f[k], h5py.Group) and LABEL in f[k]]
    if not found:
        raise DataError(
            f"{path}: no grasp found: neither the file nor any of its groups has '{LABEL}' (keys: {sorted(f)[:8]})"
        )
    return sorted(found, key=lambda kv: _natural(kv[0]))


def _natural(key: str) -> tuple[int, str]:
    tail = key.rsplit("/", 1)[-1]
    return (int(tail), key) if tail.isdigit() else (1 << 30, key)


def _image(group: Any, key: str, where: str, size: tuple[int, int]) -> np.ndarray:
    if key not in group:
        raise DataError(f"{where}: '{key}' is missing")
    arr = np.asarray(group[key][()])
    if arr.dtype == np.uint8 and arr.ndim == 1:
        return decode_bytes(arr.tobytes(), size, f"{where}/{key}")
    if arr.dtype == np.uint8 and arr.ndim == 3 and arr.shape[2] == 3:
        import cv2

        return cv2.resize(arr, (size[1], size[0]), interpolation=cv2.INTER_AREA)
    raise DataError(
        f"{where}: '{key}' is {arr.dtype} {arr.shape}; want an (H, W, 3) uint8 RGB image "
        "or the encoded bytes of one (1-D uint8)"
    )


def _label(group: Any, where: str) -> int:
    value = np.asarray(group[LABEL][()])
    if value.size != 1 or not (np.issubdtype(value.dtype, np.integer) or value.dtype == np.bool_):
        raise DataError(f"{where}: '{LABEL}' is {value.dtype} {value.shape}; want one boolean or 0/1")
    flag = int(value.reshape(-1)[0])
    if flag not in (0, 1):
        raise DataError(f"{where}: '{LABEL}' is {flag}; want 0 or 1")
    return 0 if flag else 1  # label index: 0 success, 1 failure


def _split_ids(root: Path, split: str) -> set[str] | None:
    path = root / f"{split}.txt"
    if not path.exists():
        return None
    return {line.strip() for line in path.read_text().splitlines() if line.strip()}


def _cache_path(root: Path, files: list[Path], split: str, size: tuple[int, int], sensors: int) -> Path:
    """Decoded arrays are cached beside the data, keyed by the files' names, sizes and times."""
    h = hashlib.sha1(split.encode())
    for p in [*files, root / f"{split}.txt"]:
        st = p.stat() if p.exists() else None
        h.update(f"{p.name}:{st.st_size if st else -1}:{st.st_mtime_ns if st else -1};".encode())
    return root / f".cache_grasp_{h.hexdigest()[:12]}_{sensors}x{size[0]}x{size[1]}.npz"


def load(root: Path, split: str, size: tuple[int, int], sensors: int = 2, cache: bool = True) -> PairSet:
    """The split's grasps; `sensors` 2 stacks jaw A and jaw B (6 channels), 1 keeps jaw A."""
    if sensors not in (1, 2):
        raise ValueError(f"sensors must be 1 or 2, not {sensors}")
    files = sorted([*root.glob("*.h5"), *root.glob("*.hdf5")])
    if not files:
        raise DataError(f"{root}: no .h5 files (the Calandra grasp layout)")
    cache_file = _cache_path(root, files, split, size, sensors)
    if cache and cache_file.exists():
        with np.load(cache_file, allow_pickle=False) as d:
            return PairSet(
                d["ids"].tolist(),
                d["groups"].tolist(),
                d["visual"],
                d["tactile"],
                {GRASP.name: d[GRASP.name]},
                {GRASP.name: list(GRASP.labels or ())},
            )
    data = _read(root, files, split, size, sensors)
    if cache:  # written aside and renamed: concurrent readers never see half a file
        tmp = cache_file.with_name(f"{cache_file.stem}.{os.getpid()}.tmp.npz")
        np.savez(
            tmp,
            ids=np.array(data.ids),
            groups=np.array(data.groups),
            visual=data.visual,
            tactile=data.tactile,
            grasp=data.labels[GRASP.name],
        )
        os.replace(tmp, cache_file)
    return data


def _read(root: Path, files: list[Path], split: str, size: tuple[int, int], sensors: int) -> PairSet:
    import h5py

    wanted = _split_ids(root, split)
    ids: list[str] = []
    groups: list[str] = []
    visual, tactile, labels = [], [], []
    for path in files:
        try:
            f = h5py.File(path, "r")
        except OSError as exc:
            raise DataError(f"{path}: not a readable HDF5 file ({exc})") from exc
        with f:
            for sid, group in _grasps(path, f):
                chosen = (sid in wanted) if wanted is not None else (held_out(sid) == (split == "test"))
                if not chosen:
                    continue
                where = f"{path}" + (sid[len(path.name) :] or "")
                jaws = [_image(group, k, where, size) for k in (JAW_A, JAW_B)[:sensors]]
                visual.append(_image(group, CAMERA, where, size))
                tactile.append(np.concatenate(jaws, axis=-1))
                labels.append(_label(group, where))
                ids.append(sid)
                name = f.attrs.get("object_name", path.stem)
                groups.append(name.decode() if isinstance(name, bytes) else str(name))
    if wanted is not None and (missing := wanted - set(ids)):
        raise DataError(
            f"{root / f'{split}.txt'}: {len(missing)} ids not found in the .h5 files, e.g. {sorted(missing)[0]}"
        )
    if not ids:
        raise DataError(f"{root}: the {split} split holds no grasps")
    return PairSet(
        ids,
        groups,
        np.stack(visual),
        np.stack(tactile),
        {GRASP.name: np.array(labels, np.int64)},
        {GRASP.name: list(GRASP.labels or ())},
    )
