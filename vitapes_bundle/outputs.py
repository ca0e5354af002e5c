"""Reading the model's outputs as the bundle defines them: head logits to probabilities, and the
embedding L2-normalised (what references.npz holds and the gallery compares)."""

from __future__ import annotations

import numpy as np


def softmax(logits: np.ndarray) -> np.ndarray:
    e: np.ndarray = np.exp(logits - logits.max(axis=-1, keepdims=True))
    out: np.ndarray = e / e.sum(axis=-1, keepdims=True)
    return out


def l2_normalise(x: np.ndarray) -> np.ndarray:
    norm: np.ndarray = np.linalg.norm(x, axis=-1, keepdims=True)
    out: np.ndarray = x / norm.clip(min=1e-12)
    return out
