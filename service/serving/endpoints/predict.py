"""POST /predict (and each frame of a stream): class predictions per head, the nearest references
in the gallery, and optionally the embedding."""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np
from typing_extensions import override

from service.gallery import Gallery
from service.serving.endpoint import Timing
from service.serving.endpoints.pairs import PairEndpoint, PairRequest
from service.serving.loaded import Loaded
from vitapes_bundle.bundle import Bundle
from vitapes_bundle.outputs import l2_normalise, softmax

Results = list[dict[str, Any]]  # one per pair: {"predictions", "matches", "embedding"}


class Predict(PairEndpoint[Results]):
    name = "/predict"

    @override
    async def postprocess(self, loaded: Loaded, parsed: PairRequest, outputs: dict[str, np.ndarray]) -> Results:
        # Off the event loop: the gallery search is a matrix product linear in its size, or a query
        # to the database's index.
        return await asyncio.to_thread(
            loaded.cpu.call,
            "postprocess",
            predictions,
            loaded.bundle,
            loaded.gallery,
            outputs,
            parsed.top_k,
            parsed.matches,
            parsed.include_embedding,
        )

    @override
    def answer(self, loaded: Loaded, parsed: PairRequest, outcome: Results, timing: Timing) -> dict[str, Any]:
        return {"model": loaded.model_ref(), "results": outcome, "timing": timing}


class FramePredict(Predict):
    """A stream's frame: /predict's answer with the frame's `id`."""

    @override
    def answer(self, loaded: Loaded, parsed: PairRequest, outcome: Results, timing: Timing) -> dict[str, Any]:
        return {"id": parsed.id, **super().answer(loaded, parsed, outcome, timing)}


def predictions(
    bundle: Bundle, gallery: Gallery, outputs: dict[str, np.ndarray], top_k: int, matches: int, include_embedding: bool
) -> Results:
    """Engine outputs of one request -> per-pair predictions, matches, and the embedding."""
    m = bundle.manifest
    emb = l2_normalise(outputs[m.outputs.embedding.onnx_name])
    found = gallery.search(emb, matches)
    results: Results = [{"predictions": {}, "matches": [], "embedding": None} for _ in emb]
    for head in m.outputs.heads:
        probs = softmax(outputs[head.onnx_name])
        order = np.argsort(-probs, axis=1)[:, :top_k]
        for b, row in enumerate(order):
            results[b]["predictions"][head.name] = [
                {"label": head.labels[j], "score": round(float(probs[b, j]), 6)} for j in row
            ]
    for b, res in enumerate(results):
        res["matches"] = [{"id": x.id, "label": x.label, "similarity": round(x.similarity, 6)} for x in found[b]]
        if include_embedding:
            res["embedding"] = emb[b].astype(float).tolist()
    return results
