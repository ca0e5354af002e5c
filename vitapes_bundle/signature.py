"""The model's signature: the ONNX graph's inputs (which modality feeds which input, its shape) and
outputs (the embedding first, then one logits tensor per head), as `Bundle.signature` derives them
from the manifest.

The engines, KServe v2's metadata and tensor checks, and the request pipeline all read it, so that
the names and the tactile channels are worked out in one place.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Tensor:
    name: str  # the ONNX name
    shape: tuple[int, ...]  # per pair, without the batch axis: (C, H, W) or (K,)


@dataclass(frozen=True)
class Signature:
    inputs: dict[str, Tensor]  # "visual", "tactile" -> the graph input it feeds
    outputs: tuple[Tensor, ...]  # the embedding, then each head's logits in the manifest's order

    @property
    def input_names(self) -> dict[str, str]:
        return {modality: t.name for modality, t in self.inputs.items()}

    @property
    def output_names(self) -> list[str]:
        return [t.name for t in self.outputs]

    @property
    def tactile_channels(self) -> int:
        """3 for one tactile sensor, 6 for two stacked in one input (`tactile` and `tactile_b`)."""
        return self.inputs["tactile"].shape[0]
