"""Mini-batches of normalised tensors from the uint8 pairs held in memory."""

from __future__ import annotations

import numpy as np
import torch

from model_export.data.pairs import PairSet
from model_export.data.samples import normalise_stacked
from model_export.materials import CATEGORY_NAMES, TWIN_FEEL_IDS
from model_export.training.options import TrainConfig
from vitapes_bundle.preprocess import InputSpec, normalise_batch


class PairBatches:
    """Shuffled mini-batches of normalised tensors from uint8 arrays held in memory.

    Every process of a distributed run draws the same global batches (one seed); `rows` is the
    part of each that this process reads and normalises (distributed.Ranks.rows)."""

    def __init__(
        self,
        visual: np.ndarray,
        tactile: np.ndarray,
        labels: dict[str, np.ndarray],
        specs: tuple[InputSpec, InputSpec],
        batch_size: int,
        seed: int,
        pool: np.ndarray | None = None,
        rows: slice = slice(None),
    ) -> None:
        self.visual, self.tactile, self.labels, self.rows = visual, tactile, labels, rows
        self.specs, self.batch_size = specs, batch_size
        self.rng = np.random.default_rng(seed)
        self.pool = np.arange(len(visual)) if pool is None else pool  # the pairs drawn from
        self.order = np.empty(0, np.int64)

    def next(self) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        if len(self.order) < self.batch_size:
            self.order = np.concatenate([self.order, self.rng.permutation(self.pool)])
        idx, self.order = self.order[: self.batch_size], self.order[self.batch_size :]
        idx = idx[self.rows]
        v = torch.from_numpy(normalise_batch(self.visual[idx], self.specs[0]))
        t = torch.from_numpy(normalise_stacked(self.tactile[idx], self.specs[1]))
        return v, t, {k: torch.from_numpy(a[idx]) for k, a in self.labels.items()}


def twin_pairs(
    data: PairSet, specs: tuple[InputSpec, InputSpec], opts: TrainConfig, rows: slice = slice(None)
) -> PairBatches:
    """Batches of only the twin-feel categories' pairs (`TrainConfig.twins_first`)."""
    if tuple(data.label_names.get("category", ())) != CATEGORY_NAMES:
        raise ValueError("--twins-first needs the generator's 20 categories (`synth` data)")
    pool = np.flatnonzero(np.isin(data.labels["category"], TWIN_FEEL_IDS))
    if len(pool) < opts.batch_size:
        raise ValueError(
            f"--twins-first: {opts.data} has {len(pool)} pairs of twin-feel categories, "
            f"fewer than a batch ({opts.batch_size})"
        )
    return PairBatches(
        data.visual_or_blank(), data.tactile, data.labels, specs, opts.batch_size, opts.seed + 1, pool=pool, rows=rows
    )
