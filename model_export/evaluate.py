"""Evaluate an exported bundle through the service's own engine (ONNX Runtime fp32 unless told
otherwise), on images preprocessed exactly as the service does.

- top-1 per head on the data's test split;
- zero-shot top-1: each test pair gets the label of its cosine-nearest reference, references being
  the train split of the same folder (other unseen instances), same sensor and, with --cross-data,
  queries from another sensor's rendering of the same contacts;
- the tactile-masking curve: category top-1 with a fraction p of tactile patches blanked (set to the
  channel mean, i.e. 0 after normalisation) at evaluation, p = 0, 0.2, ..., 1.0.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from model_export.data.pairs import DataError, PairSet
from model_export.data.samples import load_set, normalise_stacked, tactile_spec_of
from model_export.materials import CATEGORY_NAMES, TWIN_FEEL_IDS
from service.engines.base import Engine
from service.engines.onnxruntime_engine import OnnxRuntimeEngine
from vitapes_bundle.bundle import Bundle, load_bundle
from vitapes_bundle.outputs import l2_normalise
from vitapes_bundle.preprocess import InputSpec, normalise_batch

logger = logging.getLogger(__name__)

MASK_FRACTIONS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)


class BundleRunner:
    def __init__(self, bundle: Bundle, threads: int = 2, engine: Engine | None = None, progress: bool = False) -> None:
        self.bundle, self.progress = bundle, progress
        self.engine = engine or OnnxRuntimeEngine(bundle, bundle.model_path, "fp32", ["CPUExecutionProvider"], threads)
        self.names = self.engine.output_names

    def run(
        self,
        visual_u8: np.ndarray,
        tactile_u8: np.ndarray,
        mask_fraction: float = 0.0,
        seed: int = 0,
        batch: int = 16,
        tactile: InputSpec | None = None,
        desc: str = "evaluate",
    ) -> dict[str, np.ndarray]:
        """uint8 (N, H, W, 3) pairs -> outputs by ONNX name (embedding L2-normalised). tactile: the
        tactile frames' spec (`tactile_spec_of` the data), else the bundle's training sensor's."""
        from tqdm import tqdm

        tactile = tactile or self.bundle.tactile_spec
        rng = np.random.default_rng(seed)
        outs: dict[str, list[np.ndarray]] = {n: [] for n in self.names}
        starts = range(0, len(visual_u8), batch)
        for start in tqdm(starts, desc=desc, unit="batch", disable=not self.progress, leave=False):
            v = normalise_batch(visual_u8[start : start + batch], self.bundle.visual_spec)
            t = normalise_stacked(tactile_u8[start : start + batch], tactile)
            if mask_fraction > 0:
                t = mask_patches(t, self.bundle.manifest.architecture.patch_size, mask_fraction, rng)
            for name, value in self.engine.infer({"visual": v, "tactile": t}).items():
                outs[name].append(value)
        result = {k: np.concatenate(v) for k, v in outs.items()}
        result[self.names[0]] = l2_normalise(result[self.names[0]])
        return result


def mask_patches(x: np.ndarray, patch: int, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """Blank a random `fraction` of the patch grid of each image in x (B, C, H, W)."""
    B, _, H, W = x.shape
    gh, gw = H // patch, W // patch
    x = x.copy()
    n = int(round(fraction * gh * gw))
    for b in range(B):
        for idx in rng.choice(gh * gw, size=n, replace=False):
            r, c = divmod(int(idx), gw)
            x[b, :, r * patch : (r + 1) * patch, c * patch : (c + 1) * patch] = 0.0
    return x


def top1(logits: np.ndarray, labels: np.ndarray) -> float:
    return float((logits.argmax(1) == labels).mean())


def zero_shot(queries: np.ndarray, q_labels: np.ndarray, refs: np.ndarray, r_labels: np.ndarray) -> float:
    nearest = np.argmax(queries @ refs.T, axis=1)
    return float((r_labels[nearest] == q_labels).mean())


def top1_by_label(logits: np.ndarray, labels: np.ndarray, names: list[str]) -> dict[str, float]:
    """Top-1 among the pairs of each label that the test split holds."""
    return {names[c]: top1(logits[labels == c], labels[labels == c]) for c in np.unique(labels)}


def top1_by_feel(logits: np.ndarray, labels: np.ndarray, names: list[str]) -> dict[str, float] | None:
    """Category top-1 on the generator's categories whose feel has a twin (a material that feels
    the same: touch alone cannot tell them apart; on `synth --located-touch` data only where the
    contact sits can) and on the others; None where the labels are not the generator's categories."""
    if tuple(names) != CATEGORY_NAMES:
        return None
    mask = np.isin(labels, TWIN_FEEL_IDS)
    parts = {"twins": mask, "others": ~mask}
    return {name: top1(logits[m], labels[m]) for name, m in parts.items() if m.any()}  # `synth --twins-only`: no others


def _load(root: Path, split: str, bundle: Bundle) -> PairSet:
    data = load_set(root, split, bundle.visual_spec.size, bundle.manifest.architecture.tactile_channels // 3)
    missing = [h.name for h in bundle.manifest.outputs.heads if h.name not in data.labels]
    if missing:
        raise DataError(f"{root}: has no labels for the bundle's heads {missing} (it has {sorted(data.labels)})")
    return data


def evaluate(
    bundle_dir: Path,
    data: Path,
    cross_data: Path | None = None,
    mask_fractions: tuple[float, ...] = MASK_FRACTIONS,
    progress: bool = False,
) -> dict[str, Any]:
    """Top-1 per head, zero-shot and tactile masking on the primary (first) head of the bundle
    (`progress`: a bar over each pass's batches)."""
    bundle = load_bundle(bundle_dir)
    runner = BundleRunner(bundle, progress=progress)
    emb_name = bundle.manifest.outputs.embedding.onnx_name
    heads = {h.name: h.onnx_name for h in bundle.manifest.outputs.heads}
    primary = next(iter(heads))
    test = _load(data, "test", bundle)
    v = test.visual_or_blank()
    test_tactile = tactile_spec_of(bundle, test.sensor)  # difference frames: the data's sensor's
    out = runner.run(v, test.tactile, tactile=test_tactile, desc="evaluate test")
    report: dict[str, Any] = {"bundle": str(bundle_dir), "data": str(data), "test_pairs": len(test)}
    for head, onnx_name in heads.items():
        report[f"{head}_top1"] = top1(out[onnx_name], test.labels[head])
    if (
        "category" in heads
        and (split := top1_by_feel(out[heads["category"]], test.labels["category"], test.label_names["category"]))
        is not None
    ):
        report["category_top1_by_feel"] = split
    report[f"{primary}_top1_by_label"] = top1_by_label(
        out[heads[primary]], test.labels[primary], test.label_names[primary]
    )
    ref = _load(data, "train", bundle)  # zero-shot references; none in a set of queries only (test fraction 1)
    report["zero_shot_head"] = primary
    report["zero_shot_references"] = len(ref)
    if len(ref):
        refs = runner.run(ref.visual_or_blank(), ref.tactile, tactile=tactile_spec_of(bundle, ref.sensor))[emb_name]
        r_labels = ref.labels[primary]
        report["zero_shot_top1_same_sensor"] = zero_shot(out[emb_name], test.labels[primary], refs, r_labels)
    report[f"tactile_masking_{primary}_top1"] = {  # p = 0 is the unmasked pass above
        f"{p:.1f}": report[f"{primary}_top1"]
        if p == 0
        else top1(
            runner.run(v, test.tactile, mask_fraction=p, seed=1, tactile=test_tactile)[heads[primary]],
            test.labels[primary],
        )
        for p in mask_fractions
    }
    if cross_data is not None:
        cross = _load(cross_data, "test", bundle)
        c_out = runner.run(cross.visual_or_blank(), cross.tactile, tactile=tactile_spec_of(bundle, cross.sensor))
        report["cross_sensor_data"] = str(cross_data)
        report[f"cross_sensor_{primary}_top1"] = top1(c_out[heads[primary]], cross.labels[primary])
        if len(ref):
            report["zero_shot_top1_cross_sensor"] = zero_shot(c_out[emb_name], cross.labels[primary], refs, r_labels)
    report["manifest_metrics"] = {
        k: round(v, 4) for k, v in report.items() if isinstance(v, float) and (k.endswith("top1") or "zero_shot" in k)
    }
    return report


def write_report(report: dict[str, Any], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=2) + "\n")
