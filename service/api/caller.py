"""An HTTP request's caller and model as the request path takes them (service/serving/caller.py):
its deadline (`X-Request-Timeout-Ms`), its lane (`X-Priority`), its disconnect, and the model its
query names."""

from __future__ import annotations

from fastapi import Request

from service.serving.caller import Caller, lane_of, timeout_s
from service.serving.endpoint import ModelRef
from service.settings import Settings

TIMEOUT_HEADER = "x-request-timeout-ms"
PRIORITY_HEADER = "x-priority"


async def _wait_disconnect(request: Request) -> None:
    while True:
        message = await request.receive()
        if message["type"] == "http.disconnect":
            return


def http_caller(request: Request, settings: Settings) -> Caller:
    headers = request.headers
    return Caller(
        timeout_s(headers.get(TIMEOUT_HEADER), settings.request_timeout_ms, "header.X-Request-Timeout-Ms"),
        lambda: _wait_disconnect(request),
        lane_of(headers.get(PRIORITY_HEADER), "header.X-Priority"),
    )


def query_model(request: Request) -> ModelRef:
    """The model a request's query names (`?model=`, `?version=`)."""
    return ModelRef(request.query_params.get("model"), request.query_params.get("version"))
