"""The model's signature, derived once from the manifest: the ONNX graph's inputs (which modality
feeds which input, its shape) and outputs (the embedding first, then one logits tensor per head).

The engines, KServe v2's metadata and tensor checks, and the request pipeline all read it here,
so that the names and the tactile channels are worked out in one place.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from vitapes_bundle.bundle import Manifest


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


def signature_of(m: Manifest) -> Signature:
    visual, tactile = m.inputs.visual, m.inputs.tactile
    inputs = {
        "visual": Tensor(visual.onnx_name, (3, *visual.size)),
        "tactile": Tensor(tactile.onnx_name, (m.architecture.tactile_channels, *tactile.size)),
    }
    outputs = (
        Tensor(m.outputs.embedding.onnx_name, (m.outputs.embedding.dim,)),
        *(Tensor(h.onnx_name, (len(h.labels),)) for h in m.outputs.heads),
    )
    return Signature(inputs, outputs)
