"""The zero-shot reference gallery: embeddings of labelled pairs, computed with the bundle's own
ONNX model on images preprocessed by service.preprocess, so they match what the service computes.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from model_export.data.tag import TagItem, read_category_names, read_split
from service.pipeline import l2_normalise
from service.preprocess import ImageLimits, InputSpec, preprocess_image

_LIMITS = ImageLimits(max_bytes=64 * 1024 * 1024, max_pixels=100_000_000)


def pick_references(items: list[TagItem], per_class: int) -> list[TagItem]:
    """Up to `per_class` pairs per category, each from a different instance where possible."""
    by_class: dict[int, list[TagItem]] = defaultdict(list)
    seen: set[str] = set()
    for item in items:  # first pass: one touch per instance
        if item.instance not in seen and len(by_class[item.category]) < per_class:
            by_class[item.category].append(item)
            seen.add(item.instance)
    return [i for c in sorted(by_class) for i in by_class[c]]


def spec_of(manifest: dict[str, Any], modality: str) -> InputSpec:
    m = manifest["inputs"][modality]
    return InputSpec(tuple(m["size"]), tuple(m["mean"]), tuple(m["std"]))  # type: ignore[arg-type]


def embed_items(onnx_path: Path, manifest: dict[str, Any], root: Path, items: list[TagItem],
                batch: int = 8) -> np.ndarray:
    """(len(items), D) L2-normalised embeddings from model.onnx."""
    session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    vs, ts = spec_of(manifest, "visual"), spec_of(manifest, "tactile")
    out = []
    for start in range(0, len(items), batch):
        chunk = items[start:start + batch]
        v = np.stack([preprocess_image(i.visual_path(root).read_bytes(), vs, _LIMITS) for i in chunk])
        t = np.stack([preprocess_image(i.tactile_path(root).read_bytes(), ts, _LIMITS) for i in chunk])
        (emb,) = session.run([manifest["outputs"]["embedding"]["onnx_name"]], {"visual": v, "tactile": t})
        out.append(emb)
    emb = np.concatenate(out) if out else np.zeros((0, manifest["outputs"]["embedding"]["dim"]), np.float32)
    return l2_normalise(emb).astype(np.float32)


def build_references(onnx_path: Path, manifest: dict[str, Any], root: Path, split: str,
                     per_class: int) -> tuple[np.ndarray, list[str], list[str]]:
    names = read_category_names(root)
    items = pick_references(read_split(root, split), per_class)
    emb = embed_items(onnx_path, manifest, root, items)
    ids = [f"{names[i.category].lower().replace(' ', '_')}/{i.rel_path.removesuffix('.jpg')}" for i in items]
    return emb, ids, [names[i.category] for i in items]
