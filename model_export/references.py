"""The zero-shot reference gallery: embeddings of labelled pairs, computed with the bundle's own
ONNX model on images preprocessed by service.preprocess, so they match what the service computes.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from model_export.data.tag import TagItem, read_category_names, read_split
from service.bundle import Bundle, Manifest, References
from service.engines.onnxruntime_engine import OnnxRuntimeEngine
from service.pipeline import l2_normalise
from service.preprocess import ImageLimits, preprocess_image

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


def embed_items(bundle: Bundle, root: Path, items: list[TagItem], batch: int = 8, threads: int = 2) -> np.ndarray:
    """(len(items), D) L2-normalised embeddings from the bundle's model.onnx, through the service's
    own engine (ONNX Runtime fp32, the manifest's input and output names)."""
    engine = OnnxRuntimeEngine(bundle, bundle.model_path, "fp32", ["CPUExecutionProvider"], threads)
    name = bundle.manifest.outputs.embedding.onnx_name
    out = []
    for start in range(0, len(items), batch):
        chunk = items[start:start + batch]
        v = np.stack([preprocess_image(i.visual_path(root).read_bytes(), bundle.visual_spec, _LIMITS) for i in chunk])
        t = np.stack([preprocess_image(i.tactile_path(root).read_bytes(), bundle.tactile_spec, _LIMITS) for i in chunk])
        out.append(engine.infer({"visual": v, "tactile": t})[name])
    emb = np.concatenate(out) if out else np.zeros((0, bundle.embedding_dim), np.float32)
    return l2_normalise(emb).astype(np.float32)


def unsealed_bundle(folder: Path, manifest: dict[str, Any]) -> Bundle:
    """The bundle being written in `folder` (model.onnx there, no references or file sums yet), for
    computing its references before manifest.json is sealed."""
    no_refs = References(np.zeros((0, 1), np.float32), np.array([], dtype=str), np.array([], dtype=str))
    return Bundle(folder, Manifest.model_validate(manifest), no_refs)


def build_references(bundle: Bundle, root: Path, split: str, per_class: int) -> tuple[np.ndarray, list[str], list[str]]:
    names = read_category_names(root)
    items = pick_references(read_split(root, split), per_class)
    emb = embed_items(bundle, root, items)
    ids = [f"{names[i.category].lower().replace(' ', '_')}/{i.rel_path.removesuffix('.jpg')}" for i in items]
    return emb, ids, [names[i.category] for i in items]
