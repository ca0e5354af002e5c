"""The zero-shot reference gallery: embeddings of labelled pairs, computed with the bundle's own
ONNX model on images preprocessed by service.preprocess, so they match what the service computes.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from model_export.data.samples import PairSet, load_set, normalise_stacked
from service.pipeline import l2_normalise
from service.preprocess import InputSpec, normalise_batch


def pick_references(data: PairSet, head: str, per_class: int) -> list[int]:
    """Up to `per_class` pairs per class of `head`, each from a different group (object) where possible."""
    by_class: dict[int, list[int]] = defaultdict(list)
    seen: set[str] = set()
    for i, (label, group) in enumerate(zip(data.labels[head], data.groups, strict=True)):
        if group not in seen and len(by_class[int(label)]) < per_class:
            by_class[int(label)].append(i)
            seen.add(group)
    return [i for c in sorted(by_class) for i in by_class[c]]


def spec_of(manifest: dict[str, Any], modality: str) -> InputSpec:
    m = manifest["inputs"][modality]
    return InputSpec(tuple(m["size"]), tuple(m["mean"]), tuple(m["std"]))  # type: ignore[arg-type]


def embed_set(onnx_path: Path, manifest: dict[str, Any], data: PairSet, batch: int = 8) -> np.ndarray:
    """(len(data), D) L2-normalised embeddings from model.onnx."""
    session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    vs, ts = spec_of(manifest, "visual"), spec_of(manifest, "tactile")
    visual = data.visual_or_blank()
    out = []
    for start in range(0, len(data), batch):
        v = normalise_batch(visual[start:start + batch], vs)
        t = normalise_stacked(data.tactile[start:start + batch], ts)
        (emb,) = session.run([manifest["outputs"]["embedding"]["onnx_name"]], {"visual": v, "tactile": t})
        out.append(emb)
    emb = np.concatenate(out) if out else np.zeros((0, manifest["outputs"]["embedding"]["dim"]), np.float32)
    return l2_normalise(emb).astype(np.float32)


def build_references(onnx_path: Path, manifest: dict[str, Any], root: Path, split: str,
                     per_class: int) -> tuple[np.ndarray, list[str], list[str]]:
    """References for the manifest's first head (category by default, grasp for grasps)."""
    head = manifest["outputs"]["heads"][0]["name"]
    size = tuple(manifest["inputs"]["visual"]["size"])
    sensors = manifest["architecture"].get("tactile_channels", 3) // 3
    data = load_set(root, split, size, sensors)  # type: ignore[arg-type]
    names = data.label_names[head]
    chosen = pick_references(data, head, per_class)
    emb = embed_set(onnx_path, manifest, data.subset(np.array(chosen, np.int64)))
    labels = [names[int(data.labels[head][i])] for i in chosen]
    ids = [f"{label.lower().replace(' ', '_')}/{data.ids[i].removesuffix('.jpg')}"
           for label, i in zip(labels, chosen, strict=True)]
    return emb, ids, labels
