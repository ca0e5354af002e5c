"""The bundle's reference gallery, references.npz: its arrays (embeddings, ids, labels) and the
checks they pass on loading. The service's gallery starts from these rows.

A malformed file raises BundleError with a message naming it and the array at fault.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vitapes_bundle.errors import BundleError

__all__ = ["References", "load_references"]


@dataclass(frozen=True)
class References:
    embeddings: np.ndarray  # (R, D) float32, rows L2-normalised
    ids: np.ndarray  # (R,) str
    labels: np.ndarray  # (R,) str


def load_references(path: Path, dim: int) -> References:
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in ("embeddings", "ids", "labels") if k in data}
    except ValueError as exc:
        raise BundleError(f"{path}: must load with numpy allow_pickle=False ({exc})") from exc
    for key in ("embeddings", "ids", "labels"):
        if key not in arrays:
            raise BundleError(f"{path}: array '{key}' is missing")
    emb = arrays["embeddings"]
    if emb.dtype != np.float32 or emb.ndim != 2 or emb.shape[1] != dim:
        raise BundleError(f"{path}: 'embeddings' is {emb.dtype} {emb.shape}; want float32 [R, {dim}]")
    if len(arrays["ids"]) != len(emb) or len(arrays["labels"]) != len(emb):
        raise BundleError(f"{path}: 'ids' and 'labels' must have one entry per embedding row")
    if len(emb) and not np.allclose(np.linalg.norm(emb, axis=1), 1.0, atol=1e-3):
        raise BundleError(f"{path}: 'embeddings' rows must be L2-normalised")
    return References(emb, arrays["ids"].astype(str), arrays["labels"].astype(str))
