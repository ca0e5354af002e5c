"""The evaluation a run makes at each save: top-1 of every head on `eval_data`'s test split, with
the torch model being trained (TensorBoard's `eval/<head>_top1`, and the log). The bundle's own
figures come later from `evaluate`, through ONNX Runtime; this one is for watching a run learn."""

from __future__ import annotations

import torch
from torch import nn

from model_export.data.pairs import PairSet
from model_export.data.samples import normalise_stacked
from vitapes_bundle.preprocess import InputSpec, normalise_batch


@torch.no_grad()
def top1_by_head(
    model: nn.Module, data: PairSet, specs: tuple[InputSpec, InputSpec], device: torch.device, batch: int = 64
) -> dict[str, float]:
    """Share of `data`'s pairs whose top-1 label is right, per head the model and the data share."""
    was_training = model.training
    model.eval()
    visual = data.visual_or_blank()
    right = dict.fromkeys(data.labels, 0)
    for start in range(0, len(data), batch):
        v = torch.from_numpy(normalise_batch(visual[start : start + batch], specs[0])).to(device)
        t = torch.from_numpy(normalise_stacked(data.tactile[start : start + batch], specs[1])).to(device)
        out = model(v, t)
        for head in right:
            if head in out:
                labels = torch.from_numpy(data.labels[head][start : start + batch]).to(device)
                right[head] += int((out[head].argmax(-1) == labels).sum())
    model.train(was_training)
    return {f"{head}_top1": n / max(len(data), 1) for head, n in right.items()}
