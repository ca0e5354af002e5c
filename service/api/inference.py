"""POST /predict and POST /embed: one or more pairs in (JSON or multipart), the model's answer out.

Their steps (service/serving/request_path.py) are built here from a `read` coroutine that yields the
request's pairs, so the frame stream (service/api/stream.py) runs /predict's steps on each of its
messages. The model is the one the body names (`model`, `version`), else the query's
(`?model=`, `?version=`), else the server's default."""

from __future__ import annotations

import asyncio
import dataclasses
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np
from fastapi import APIRouter, Request
from pydantic import BaseModel

from service.api import auth, http_errors
from service.api.openapi import body_schema
from service.api.parsing import read_pairs
from service.api.schemas import EmbedRequest, EmbedResponse, PredictRequest, PredictResponse
from service.serving.pipeline import RawPair, postprocess
from service.serving.request_path import ModelRef, RequestPath, Steps, Work, image_work
from service.serving.state import AppState, Loaded
from vitapes_bundle.outputs import l2_normalise

Read = Callable[[], Awaitable[tuple[list[RawPair], Any]]]
Parsed = tuple[list[RawPair], Any]


def query_model(request: Request) -> ModelRef:
    """The model a request's query names (`?model=`, `?version=`)."""
    return request.query_params.get("model"), request.query_params.get("version")


def body_model(parsed: Parsed) -> ModelRef | None:
    req = parsed[1]
    return (req.model, req.version) if getattr(req, "model", None) or getattr(req, "version", None) else None


def pair_work(loaded: Loaded, parsed: Parsed) -> Work:
    pairs, req = parsed
    # A stream's frame may name its lane (StreamFrame.priority); an HTTP request names it in a header.
    return dataclasses.replace(image_work(loaded, pairs), priority=getattr(req, "priority", None))


def predict_steps(read: Read, model: ModelRef = (None, None)) -> Steps[Parsed, list[dict[str, Any]]]:
    async def predictions(loaded: Loaded, parsed: Parsed, outputs: dict[str, np.ndarray]) -> Any:
        req = parsed[1]
        # Off the event loop: the gallery search is a matrix product linear in its size, or a query
        # to the database's index.
        return await asyncio.to_thread(
            postprocess, loaded.bundle, loaded.gallery, outputs, req.top_k, req.matches, req.include_embedding
        )

    def answer(loaded: Loaded, _parsed: Parsed, results: Any, timing: dict[str, Any]) -> dict[str, Any]:
        return {"model": loaded.model_ref(), "results": results, "timing": timing}

    return Steps("/predict", read, pair_work, predictions, answer, model=model, model_of=body_model)


def embed_steps(read: Read, model: ModelRef = (None, None)) -> Steps[Parsed, np.ndarray]:
    async def embeddings(loaded: Loaded, _parsed: Parsed, outputs: dict[str, np.ndarray]) -> np.ndarray:
        return l2_normalise(outputs[loaded.bundle.manifest.outputs.embedding.onnx_name])

    def answer(loaded: Loaded, _parsed: Parsed, emb: np.ndarray, timing: dict[str, Any]) -> dict[str, Any]:
        return {"model": loaded.model_ref(), "dim": int(emb.shape[1]), "embeddings": emb.tolist(), "timing": timing}

    return Steps("/embed", read, pair_work, embeddings, answer, model=model, model_of=body_model)


def router(state: AppState, path: RequestPath) -> APIRouter:
    r = APIRouter()
    settings, err = state.settings, http_errors.ERROR_RESPONSES
    reads = auth.reads(settings)

    def reader(request: Request, model: type[BaseModel]) -> Read:
        return lambda: read_pairs(request, settings, model)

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
        return await path.run(request, predict_steps(reader(request, PredictRequest), query_model(request)))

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
        return await path.run(request, embed_steps(reader(request, EmbedRequest), query_model(request)))

    return r
