"""The zero-shot gallery: GET, POST /references and DELETE /references/{id}."""

from __future__ import annotations

import asyncio
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Path, Request, Response

from service.api import auth, http_errors
from service.api.inference import body_model, query_model
from service.api.openapi import body_schema
from service.api.parsing import content_type, read_json_pairs
from service.api.schemas import (
    MODEL_QUERY,
    REFERENCE_ID_PATTERN,
    VERSION_QUERY,
    ReferencesAdd,
    ReferencesAdded,
    ReferencesList,
)
from service.errors import UnsupportedMediaType
from service.serving.pipeline import RawPair
from service.serving.request_path import RequestPath, Steps, Work, image_work
from service.serving.state import AppState, Loaded
from vitapes_bundle.outputs import l2_normalise

Parsed = tuple[list[RawPair], ReferencesAdd]


def _add_steps(request: Request, state: AppState) -> Steps[Parsed, int]:
    async def parse() -> Parsed:
        if content_type(request) != "application/json":
            raise UnsupportedMediaType("POST /references takes application/json")
        return await read_json_pairs(request, state.settings, ReferencesAdd, items="items")

    def work(loaded: Loaded, parsed: Parsed) -> Work:
        loaded.gallery.require_writable()
        return image_work(loaded, parsed[0])

    async def store(loaded: Loaded, parsed: Parsed, outputs: dict[str, np.ndarray]) -> int:
        req = parsed[1]
        emb = l2_normalise(outputs[loaded.bundle.manifest.outputs.embedding.onnx_name])
        await asyncio.to_thread(loaded.gallery.add, [it.id for it in req.items], [it.label for it in req.items], emb)
        return len(loaded.gallery)

    def answer(loaded: Loaded, parsed: Parsed, count: int, _timing: dict[str, Any]) -> dict[str, Any]:
        return {"model": loaded.model_ref(), "added": [it.id for it in parsed[1].items], "count": count}

    # A registration of many references goes to the batcher a batch at a time.
    return Steps(
        "/references",
        parse,
        work,
        store,
        answer,
        model=query_model(request),
        model_of=body_model,
        chunk=state.settings.max_batch_size,
    )


def router(state: AppState, path: RequestPath) -> APIRouter:
    r = APIRouter()
    settings, err = state.settings, http_errors.ERROR_RESPONSES
    reads, writes = auth.reads(settings), auth.writes(settings)

    @r.get(
        "/references",
        response_model=ReferencesList,
        responses={404: err[404], 503: err[503]},
        tags=["references"],
        dependencies=reads,
    )
    async def list_references(model: str | None = MODEL_QUERY, version: str | None = VERSION_QUERY) -> Any:
        """A model's zero-shot gallery: bundled references and those registered at run time."""
        loaded = state.require(model, version)
        items = loaded.gallery.items()
        return {"model": loaded.model_ref(), "count": len(items), "items": items}

    @r.post(
        "/references",
        response_model=ReferencesAdded,
        status_code=201,
        responses=err,
        tags=["references"],
        dependencies=writes,
        openapi_extra=body_schema(ReferencesAdd, multipart=False),
    )
    async def add_references(request: Request) -> Any:
        """Register labelled pairs, all or none (persisted in the gallery store); needs the API key if set."""
        return await path.run(request, _add_steps(request, state))

    @r.delete("/references/{ref_id:path}", status_code=204, responses=err, tags=["references"], dependencies=writes)
    async def delete_reference(
        ref_id: Annotated[str, Path(pattern=REFERENCE_ID_PATTERN, max_length=200)],
        model: str | None = MODEL_QUERY,
        version: str | None = VERSION_QUERY,
    ) -> Response:
        """Remove a run-time reference from a model's gallery; needs the API key if set."""
        loaded = state.require(model, version)
        await asyncio.to_thread(loaded.gallery.delete, ref_id)
        return Response(status_code=204)

    return r
