"""POST /predict and POST /embed: one or more pairs in (JSON or multipart), the model's answer out."""

from __future__ import annotations

import asyncio
from typing import Any

from fastapi import APIRouter, Request
from pydantic import BaseModel

from service.api import auth, http_errors
from service.api.openapi import body_schema
from service.api.parsing import read_pairs
from service.api.schemas import EmbedRequest, EmbedResponse, PredictRequest, PredictResponse
from service.serving.pipeline import postprocess
from service.serving.request_path import Computed, RequestPath, image_work
from service.serving.state import AppState, Loaded
from vitapes_bundle.outputs import l2_normalise


def router(state: AppState, path: RequestPath) -> APIRouter:
    r = APIRouter()
    settings, err = state.settings, http_errors.ERROR_RESPONSES
    reads = auth.reads(settings)

    async def run_model(request: Request, model: type[BaseModel]) -> tuple[Loaded, Any, Computed]:
        loaded, started = path.admit()
        with state.tracing.span("parse"):
            pairs, req = await read_pairs(request, settings, model)
        return loaded, req, await path.compute(request, loaded, image_work(loaded, pairs), started)

    @r.post(
        "/predict",
        response_model=PredictResponse,
        responses=err,
        tags=["inference"],
        dependencies=reads,
        openapi_extra=body_schema(PredictRequest, multipart=True),
    )
    async def predict(request: Request) -> Any:
        """Class predictions per head, nearest references, and optionally the embedding."""
        loaded, req, done = await run_model(request, PredictRequest)
        # Off the event loop: the gallery search is a matrix product linear in its size, or a query
        # to the database's index.
        with state.tracing.span("postprocess and gallery search", matches=req.matches, gallery=len(loaded.gallery)):
            results = await asyncio.to_thread(
                postprocess, loaded.bundle, loaded.gallery, done.outputs, req.top_k, req.matches, req.include_embedding
            )
        return {"model": loaded.model_ref(), "results": results, "timing": path.served("/predict", done)}

    @r.post(
        "/embed",
        response_model=EmbedResponse,
        responses=err,
        tags=["inference"],
        dependencies=reads,
        openapi_extra=body_schema(EmbedRequest, multipart=True),
    )
    async def embed(request: Request) -> Any:
        """L2-normalised embeddings of the pairs."""
        loaded, _, done = await run_model(request, EmbedRequest)
        with state.tracing.span("encode"):
            emb = l2_normalise(done.outputs[loaded.bundle.manifest.outputs.embedding.onnx_name])
            return {
                "model": loaded.model_ref(),
                "dim": int(emb.shape[1]),
                "embeddings": emb.tolist(),
                "timing": path.served("/embed", done),
            }

    return r
