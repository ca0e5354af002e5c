"""POST /references: labelled pairs embedded and registered in the model's zero-shot gallery,
all or none."""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from typing_extensions import override

from service.serving.endpoint import Endpoint, ModelRef, Timing, Work
from service.serving.endpoints.pairs import image_work
from service.serving.loaded import Loaded
from service.serving.preprocessor import RawPair
from vitapes_bundle.outputs import l2_normalise


@dataclass(frozen=True)
class NewReferences:
    """Parsed POST /references: one id and label per pair."""

    pairs: list[RawPair]
    ids: list[str]
    labels: list[str]
    model: ModelRef = field(default_factory=ModelRef)


class AddReferences(Endpoint[NewReferences, int]):
    name = "/references"

    def __init__(self, chunk: int) -> None:
        self.chunk = chunk  # a registration of many references goes to the batcher a batch at a time

    @override
    def model_of(self, parsed: NewReferences) -> ModelRef:
        return parsed.model

    @override
    def work(self, loaded: Loaded, parsed: NewReferences) -> Work:
        loaded.gallery.require_writable()
        return image_work(loaded, parsed.pairs)

    @override
    async def postprocess(self, loaded: Loaded, parsed: NewReferences, outputs: dict[str, np.ndarray]) -> int:
        emb = l2_normalise(outputs[loaded.bundle.manifest.outputs.embedding.onnx_name])
        await asyncio.to_thread(loaded.gallery.add, parsed.ids, parsed.labels, emb)
        return len(loaded.gallery)

    @override
    def answer(self, loaded: Loaded, parsed: NewReferences, outcome: int, timing: Timing) -> dict[str, Any]:
        return {"model": loaded.model_ref(), "added": parsed.ids, "count": outcome}
