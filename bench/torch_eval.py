"""A trained checkpoint evaluated in torch, on any device, without exporting a bundle.

Used by the prepared GPU session (bench/gpu_session.py; `OUT=out/gpu_session bash
bench/gpu_session.sh`), where exporting to ONNX and evaluating on the CPU would cost minutes a
model. It measures what `python -m model_export evaluate --mask-fractions 0` reports, under the
same keys: top-1 per head on the test split, zero-shot top-1 against the train split's embeddings
(same sensor) and, with `cross`, the other sensor's category top-1 and zero-shot top-1. Pairs are
preprocessed as the bundle would be (the checkpoint's input specs; for a model fed difference frames,
each data set's sensor's no-contact frame subtracted) and run in float32 (TF32 off), where the
model cards' figures come from ONNX Runtime fp32 of the exported bundle: the two agree to rounding,
not bit for bit.

`model_export.evaluate` is not imported: it loads the service's engines and the bundle schema,
whose packages a bare GPU image need not have; `top1` and `zero_shot` below are its definitions.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model_export.data.pairs import PairSet
from model_export.data.samples import load_set, normalise_stacked
from model_export.model import ViTaPEs
from model_export.training.checkpoints import load_checkpoint
from vitapes_bundle.preprocess import InputSpec, normalise_batch
from vitapes_bundle.sensors import load_frame


def top1(logits: np.ndarray, labels: np.ndarray) -> float:
    return float((logits.argmax(1) == labels).mean())


def zero_shot(queries: np.ndarray, q_labels: np.ndarray, refs: np.ndarray, r_labels: np.ndarray) -> float:
    nearest = np.argmax(queries @ refs.T, axis=1)
    return float((r_labels[nearest] == q_labels).mean())


def spec_of(entry: dict[str, Any]) -> InputSpec:
    """A checkpoint's `inputs` entry (InputSpec.describe) -> the spec."""
    size = tuple(entry["size"])
    return InputSpec(
        (int(size[0]), int(size[1])),
        tuple(entry["mean"]),
        tuple(entry["std"]),
        entry.get("decode", "full"),
        entry.get("resize", "cv2.INTER_AREA"),
    )


class TactileSpecs:
    """The tactile spec for each sensor's frames: the training spec, minus that sensor's
    no-contact frame where the model was trained on difference frames."""

    def __init__(self, checkpoint: Path, meta: dict[str, Any], frames: dict[str, Path]) -> None:
        entry = meta["inputs"]["tactile"]
        self.base = spec_of(entry)
        self.trained_on: str | None = entry.get("reference_sensor")
        self.frames = dict(frames)
        if self.trained_on is not None:
            self.frames[self.trained_on] = checkpoint.parent / entry["reference_file"]

    def for_sensor(self, sensor: str | None) -> InputSpec:
        if self.trained_on is None:
            return self.base
        name = sensor or self.trained_on
        if name not in self.frames:
            raise ValueError(f"no no-contact frame for sensor {name!r} (have {sorted(self.frames)})")
        return self.base.with_reference(load_frame(self.frames[name], self.base))


@contextmanager
def full_float32() -> Iterator[None]:
    """float32 matrix products and convolutions without TF32, as ONNX Runtime fp32 computes."""
    saved = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = saved


def run(model: ViTaPEs, data: PairSet, visual: InputSpec, tactile: InputSpec, batch: int = 64) -> dict[str, np.ndarray]:
    """Outputs by name for every pair: `embedding` (L2-normalised) and each head's logits."""
    device = next(model.parameters()).device
    outs: dict[str, list[np.ndarray]] = {}
    v_u8 = data.visual_or_blank()
    with torch.inference_mode(), full_float32():
        for start in range(0, len(data), batch):
            v = torch.from_numpy(normalise_batch(v_u8[start : start + batch], visual)).to(device)
            t = torch.from_numpy(normalise_stacked(data.tactile[start : start + batch], tactile)).to(device)
            for name, value in model(v, t).items():
                outs.setdefault(name, []).append(value.float().cpu().numpy())
    result = {k: np.concatenate(v) for k, v in outs.items()}
    emb = result["embedding"]
    result["embedding"] = emb / np.maximum(np.linalg.norm(emb, axis=1, keepdims=True), 1e-12)
    return result


def evaluate_checkpoint(
    checkpoint: Path, data: Path, cross: Path | None, frames: dict[str, Path], device: str, batch: int = 64
) -> dict[str, Any]:
    """`model_export evaluate --mask-fractions 0`'s figures of a checkpoint (final.safetensors)."""
    model, meta = load_checkpoint(checkpoint)
    model.to(device)
    visual = spec_of(meta["inputs"]["visual"])
    tactile = TactileSpecs(checkpoint, meta, frames)
    channels = model.cfg.tactile_channels // 3
    heads = list(model.heads)
    primary = heads[0]
    test = load_set(data, "test", visual.size, channels)
    out = run(model, test, visual, tactile.for_sensor(test.sensor), batch)
    report: dict[str, Any] = {"checkpoint": str(checkpoint), "data": str(data), "test_pairs": len(test)}
    report.update({f"{h}_top1": top1(out[h], test.labels[h]) for h in heads})
    ref = load_set(data, "train", visual.size, channels)
    report["zero_shot_head"], report["zero_shot_references"] = primary, len(ref)
    refs = run(model, ref, visual, tactile.for_sensor(ref.sensor), batch)["embedding"]
    report["zero_shot_top1_same_sensor"] = zero_shot(out["embedding"], test.labels[primary], refs, ref.labels[primary])
    if cross is not None:
        other = load_set(cross, "test", visual.size, channels)
        c_out = run(model, other, visual, tactile.for_sensor(other.sensor), batch)
        report["cross_sensor_data"] = str(cross)
        report[f"cross_sensor_{primary}_top1"] = top1(c_out[primary], other.labels[primary])
        report["zero_shot_top1_cross_sensor"] = zero_shot(
            c_out["embedding"], other.labels[primary], refs, ref.labels[primary]
        )
    return report
