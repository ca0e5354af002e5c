"""POST /embed: the L2-normalised embedding of each pair."""

from __future__ import annotations

from typing import Any

import numpy as np
from typing_extensions import override

from service.serving.endpoint import Endpoint, ModelRef, Timing, Work
from service.serving.endpoints.pairs import PairRequest, image_work
from service.serving.loaded import Loaded
from vitapes_bundle.outputs import l2_normalise


class Embed(Endpoint[PairRequest, np.ndarray]):
    name = "/embed"

    @override
    def model_of(self, parsed: PairRequest) -> ModelRef:
        return parsed.model

    @override
    def work(self, loaded: Loaded, parsed: PairRequest) -> Work:
        return image_work(loaded, parsed.pairs, parsed.priority)

    @override
    async def postprocess(self, loaded: Loaded, parsed: PairRequest, outputs: dict[str, np.ndarray]) -> np.ndarray:
        return l2_normalise(outputs[loaded.bundle.manifest.outputs.embedding.onnx_name])

    @override
    def answer(self, loaded: Loaded, parsed: PairRequest, outcome: np.ndarray, timing: Timing) -> dict[str, Any]:
        return {
            "model": loaded.model_ref(),
            "dim": int(outcome.shape[1]),
            "embeddings": outcome.tolist(),
            "timing": timing,
        }
