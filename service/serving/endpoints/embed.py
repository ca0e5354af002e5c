"""POST /embed: the L2-normalised embedding of each pair."""

from __future__ import annotations

from typing import Any

import numpy as np
from typing_extensions import override

from service.serving.endpoint import Timing
from service.serving.endpoints.pairs import PairEndpoint, PairRequest
from service.serving.loaded import Loaded
from vitapes_bundle.outputs import l2_normalise


class Embed(PairEndpoint[np.ndarray]):
    name = "/embed"

    @override
    async def postprocess(self, loaded: Loaded, parsed: PairRequest, outputs: dict[str, np.ndarray]) -> np.ndarray:
        return loaded.cpu.call("postprocess", l2_normalise, outputs[loaded.bundle.manifest.outputs.embedding.onnx_name])

    @override
    def answer(self, loaded: Loaded, parsed: PairRequest, outcome: np.ndarray, timing: Timing) -> dict[str, Any]:
        return {
            "model": loaded.model_ref(),
            "dim": int(outcome.shape[1]),
            "embeddings": outcome.tolist(),
            "timing": timing,
        }
