"""POST /predict and POST /embed over HTTP: JSON or multipart in, the endpoint's answer out.

The model is the one the body names (`model`, `version`), else the query's (`?model=`,
`?version=`), else the server's default. The steps are the endpoints' (service/serving/endpoints/).
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request

from service.api import auth, http_errors
from service.api.caller import http_caller, query_model
from service.api.openapi import body_schema
from service.api.parsing import read_pairs
from service.api.schemas import EmbedRequest, EmbedResponse, PredictRequest, PredictResponse
from service.serving.app_state import AppState
from service.serving.endpoint import Call
from service.serving.endpoints.embed import Embed
from service.serving.endpoints.pairs import PairRequest
from service.serving.endpoints.predict import Predict
from service.serving.request_path import RequestPath


def router(state: AppState, path: RequestPath) -> APIRouter:
    r = APIRouter()
    settings, err = state.settings, http_errors.ERROR_RESPONSES
    reads = auth.reads(settings)
    predictor, embedder = Predict(), Embed()

    def call(request: Request, schema: type[PredictRequest] | type[EmbedRequest]) -> Call[PairRequest]:
        return Call(http_caller(request, settings), lambda: read_pairs(request, settings, schema), query_model(request))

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
        return await path.run(predictor, call(request, PredictRequest))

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
        return await path.run(embedder, call(request, EmbedRequest))

    return r
