"""The zero-shot gallery: GET, POST /references and DELETE /references/{id}."""

from __future__ import annotations

import asyncio
from typing import Annotated, Any

from fastapi import APIRouter, Path, Request, Response

from service.api import auth, http_errors
from service.api.caller import http_caller, query_model
from service.api.openapi import body_schema
from service.api.parsing import read_references
from service.api.schemas import (
    MODEL_QUERY,
    REFERENCE_ID_PATTERN,
    VERSION_QUERY,
    ReferencesAdd,
    ReferencesAdded,
    ReferencesList,
)
from service.serving.app_state import AppState
from service.serving.endpoint import Call
from service.serving.endpoints.references import AddReferences
from service.serving.request_path import RequestPath


def router(state: AppState, path: RequestPath) -> APIRouter:
    r = APIRouter()
    settings, err = state.settings, http_errors.ERROR_RESPONSES
    reads, writes = auth.reads(settings), auth.writes(settings)
    adding = AddReferences(chunk=settings.max_batch_size)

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
        call = Call(http_caller(request, settings), lambda: read_references(request, settings), query_model(request))
        return await path.run(adding, call)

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
