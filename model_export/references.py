"""The zero-shot reference gallery: embeddings of labelled pairs, computed with the bundle's own
ONNX model on images preprocessed by vitapes_bundle.preprocess, so they match what the service computes.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from model_export.data.pairs import PairSet
from model_export.data.samples import load_set, normalise_stacked, tactile_spec_of
from service.engines.onnxruntime_engine import OnnxRuntimeEngine
from vitapes_bundle.bundle import Bundle, Manifest, References, load_sensor_frames
from vitapes_bundle.outputs import l2_normalise
from vitapes_bundle.preprocess import normalise_batch

if TYPE_CHECKING:
    from model_export.cli.bundle_verbs import ReferencesConfig


def pick_references(data: PairSet, head: str, per_class: int) -> list[int]:
    """Up to `per_class` pairs per class of `head`, each from a different group (object) where possible."""
    by_class: dict[int, list[int]] = defaultdict(list)
    seen: set[str] = set()
    for i, (label, group) in enumerate(zip(data.labels[head], data.groups, strict=True)):
        if group not in seen and len(by_class[int(label)]) < per_class:
            by_class[int(label)].append(i)
            seen.add(group)
    return [i for c in sorted(by_class) for i in by_class[c]]


def embed_set(bundle: Bundle, data: PairSet, batch: int = 8, threads: int = 2) -> np.ndarray:
    """(len(data), D) L2-normalised embeddings from the bundle's model.onnx, through the service's
    own engine (ONNX Runtime fp32, the manifest's input and output names); tactile frames as the
    data's sensor's (`PairSet.sensor`)."""
    engine = OnnxRuntimeEngine(bundle, bundle.model_path, "fp32", ["CPUExecutionProvider"], threads)
    name = bundle.manifest.outputs.embedding.onnx_name
    visual = data.visual_or_blank()
    tactile = tactile_spec_of(bundle, data.sensor)
    out = []
    for start in range(0, len(data), batch):
        v = normalise_batch(visual[start : start + batch], bundle.visual_spec)
        t = normalise_stacked(data.tactile[start : start + batch], tactile)
        out.append(engine.infer({"visual": v, "tactile": t})[name])
    emb = np.concatenate(out) if out else np.zeros((0, bundle.embedding_dim), np.float32)
    return l2_normalise(emb).astype(np.float32)


def unsealed_bundle(folder: Path, manifest: dict[str, Any]) -> Bundle:
    """The bundle being written in `folder` (model.onnx there, no references or file sums yet), for
    computing its references before manifest.json is sealed."""
    no_refs = References(np.zeros((0, 1), np.float32), np.array([], dtype=str), np.array([], dtype=str))
    checked = Manifest.model_validate(manifest)
    return Bundle(folder, checked, no_refs, load_sensor_frames(folder, checked))


def build_references(bundle: Bundle, root: Path, split: str, per_class: int) -> tuple[np.ndarray, list[str], list[str]]:
    """References for the manifest's first head (category by default, grasp for grasps)."""
    m = bundle.manifest
    head = m.outputs.heads[0].name
    data = load_set(root, split, tuple(m.inputs.visual.size), m.architecture.tactile_channels // 3)  # type: ignore[arg-type]
    names = data.label_names[head]
    chosen = pick_references(data, head, per_class)
    emb = embed_set(bundle, data.subset(np.array(chosen, np.int64)))
    labels = [names[int(data.labels[head][i])] for i in chosen]
    ids = [
        f"{label.lower().replace(' ', '_')}/{data.ids[i].removesuffix('.jpg')}"
        for label, i in zip(labels, chosen, strict=True)
    ]
    return emb, ids, labels


def write_references(path: Path, embeddings: np.ndarray, ids: list[str], labels: list[str]) -> None:
    emb = l2_normalise(embeddings.astype(np.float32))
    np.savez(path, embeddings=emb, ids=np.array(ids, dtype=str), labels=np.array(labels, dtype=str))


def rebuild_references(cfg: ReferencesConfig) -> int:
    """The `references` verb: the bundle's references.npz rebuilt from `cfg.data`; returns how many."""
    import json

    from vitapes_bundle.bundle import load_bundle, write_manifest

    manifest = json.loads((cfg.bundle / "manifest.json").read_text())
    emb, ids, labels = build_references(unsealed_bundle(cfg.bundle, manifest), cfg.data, cfg.split, cfg.per_class)
    write_references(cfg.bundle / "references.npz", emb, ids, labels)
    write_manifest(cfg.bundle, manifest)
    load_bundle(cfg.bundle)  # the sums and the schema hold
    return len(ids)
