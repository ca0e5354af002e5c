"""What the model is fed: the normalisation of each stream, and the tactile reference frame.

The visual statistics are ImageNet's; the tactile ones a public reimplementation's on Touch-and-Go
(see PAPER.md). A run with `tactile_reference` feeds difference frames (frame minus the sensor's
no-contact frame) standardised by their own measured mean and std.
"""

from __future__ import annotations

import logging

import numpy as np
import torch

from model_export.config import ViTaPEsConfig
from model_export.data.pairs import PairSet
from model_export.training.options import TrainConfig
from vitapes_bundle.preprocess import InputSpec, load_rgb, normalise_batch

logger = logging.getLogger(__name__)

VISUAL_SPEC = InputSpec((224, 224), (0.485, 0.456, 0.406), (0.229, 0.224, 0.225))
TACTILE_SPEC = InputSpec((224, 224), (0.518, 0.503, 0.515), (0.139, 0.113, 0.135))


def specs_for(cfg: ViTaPEsConfig) -> tuple[InputSpec, InputSpec]:
    size = (cfg.img_size, cfg.img_size)
    return (InputSpec(size, VISUAL_SPEC.mean, VISUAL_SPEC.std), InputSpec(size, TACTILE_SPEC.mean, TACTILE_SPEC.std))


def background_estimate(tactile_u8: np.ndarray, spec: InputSpec, max_frames: int = 256, seed: int = 0) -> torch.Tensor:
    """The sensor's no-contact frame, estimated as the per-pixel median of training frames.

    Contacts fall at different places in different frames, so the median keeps the background
    (gel, markers, illumination). (N, H, W, 3) uint8 -> (1, 3, H, W) normalised with `spec`."""
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(tactile_u8), size=min(max_frames, len(tactile_u8)), replace=False)
    median = torch.from_numpy(tactile_u8[np.sort(pick)]).median(dim=0).values.numpy()  # (H, W, 3)
    return torch.from_numpy(normalise_batch(median[None], spec))


def reference_spec(
    tactile_u8: np.ndarray, reference: np.ndarray, spec: InputSpec, max_frames: int = 512, seed: int = 0
) -> InputSpec:
    """`spec` subtracting `reference`, with the mean and std of the difference (on the [0, 1] scale)
    measured per channel over up to `max_frames` training frames, so the model's inputs stay standardised."""
    rng = np.random.default_rng(seed)
    pick = np.sort(rng.choice(len(tactile_u8), size=min(max_frames, len(tactile_u8)), replace=False))
    diff = (tactile_u8[pick].astype(np.float32) - reference.astype(np.float32)) / 255.0
    mean = tuple(round(float(m), 5) for m in diff.mean(axis=(0, 1, 2)))
    std = tuple(round(float(s), 5) for s in diff.std(axis=(0, 1, 2)))
    return InputSpec(spec.size, mean, std, spec.decode).with_reference(reference)  # type: ignore[arg-type]


def with_tactile_reference(
    specs: tuple[InputSpec, InputSpec], data: PairSet, opts: TrainConfig, write: bool = True
) -> tuple[tuple[InputSpec, InputSpec], dict[str, str]]:
    """The specs with the tactile one subtracting the training sensor's no-contact frame, and what the
    checkpoint records of it. The frame's file is copied into the run folder, where export finds it
    (`write`: by rank 0 alone, in a distributed run)."""
    assert opts.tactile_reference is not None
    if data.tactile.shape[-1] != 3:
        raise ValueError("--tactile-reference needs one 3-channel tactile frame per pair")
    sensor = opts.sensor or data.sensor or "default"
    raw = opts.tactile_reference.read_bytes()
    frame = load_rgb(raw, specs[1])
    copy = opts.out / f"tactile_reference_{sensor}{opts.tactile_reference.suffix.lower()}"
    if write:
        opts.out.mkdir(parents=True, exist_ok=True)
        copy.write_bytes(raw)
    spec = reference_spec(data.tactile, frame, specs[1], seed=opts.seed)
    logger.info(
        "tactile frames minus %s's no-contact frame %s: mean %s std %s",
        sensor,
        opts.tactile_reference,
        spec.mean,
        spec.std,
    )
    return (specs[0], spec), {"reference_sensor": sensor, "reference_file": copy.name}
