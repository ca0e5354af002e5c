"""The zero-shot gallery: GET, POST /references and DELETE /references/{id}."""

from __future__ import annotations

import asyncio
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Path, Request, Response

from service.api import auth, http_errors
from service.api.openapi import body_schema
from service.api.parsing import content_type, read_json_pairs
from service.api.schemas import REFERENCE_ID_PATTERN, ReferencesAdd, ReferencesAdded, ReferencesList
from service.errors import UnsupportedMediaType
from service.serving.request_path import RequestPath, Steps, Work, image_work
from service.serving.state import AppState, Loaded
from vitapes_bundle.outputs import l2_normalise


def _add_steps(request: Request, state: AppState) -> Steps[ReferencesAdd, int]:
    async def parse(loaded: Loaded) -> tuple[ReferencesAdd, Work]:
        if content_type(request) != "application/json":
            raise UnsupportedMediaType("POST /references takes application/json")
        pairs, req = await read_json_pairs(request, state.settings, ReferencesAdd, items="items")
        loaded.gallery.require_writable()
        return req, image_work(loaded, pairs)

    async def store(loaded: Loaded, req: ReferencesAdd, outputs: dict[str, np.ndarray]) -> int:
        emb = l2_normalise(outputs[loaded.bundle.manifest.outputs.embedding.onnx_name])
        await asyncio.to_thread(loaded.gallery.add, [it.id for it in req.items], [it.label for it in req.items], emb)
        return len(loaded.gallery)

    def answer(_loaded: Loaded, req: ReferencesAdd, count: int, _timing: dict[str, Any]) -> dict[str, Any]:
        return {"added": [it.id for it in req.items], "count": count}

    # A registration of many references goes to the batcher a batch at a time.
    return Steps("/references", parse, store, answer, chunk=state.settings.max_batch_size)


def router(state: AppState, path: RequestPath) -> APIRouter:
    r = APIRouter()
    settings, err = state.settings, http_errors.ERROR_RESPONSES
    reads, writes = auth.reads(settings), auth.writes(settings)

    @r.get("/references", response_model=ReferencesList, tags=["references"], dependencies=reads)
    async def list_references() -> Any:
        """The zero-shot gallery: bundled references and those registered at run time."""
        loaded = state.require()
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
    async def delete_reference(ref_id: Annotated[str, Path(pattern=REFERENCE_ID_PATTERN, max_length=200)]) -> Response:
        """Remove a run-time reference; needs the API key if set."""
        loaded = state.require()
        await asyncio.to_thread(loaded.gallery.delete, ref_id)
        return Response(status_code=204)

    return r
