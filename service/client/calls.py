"""The API without I/O: each HTTP call described once as a `Call` (method, path, headers, body, and
how to read the answer), which the blocking and the async client both send, each its own way.

An error answer becomes `VitapesError` when the call's answer is read."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Generic, TypeVar
from urllib.parse import quote

import httpx
from pydantic import BaseModel

from service.client.bodies import embed_body, predict_body, references_body
from service.client.values import Pair, Reference, VitapesError
from service.protocol.answers import EmbedResponse, Health, PredictResponse, ReferencesAdded, ReferencesList

T = TypeVar("T")
Model = TypeVar("Model", bound=BaseModel)
Http = httpx.Client | httpx.AsyncClient


@dataclass(frozen=True)
class Call(Generic[T]):
    """One request of the API and how its answer is read (`read` raises VitapesError on an error)."""

    method: str
    path: str
    headers: Mapping[str, str]
    read: Callable[[httpx.Response], T]
    body: bytes | None = None

    def request(self, http: Http) -> httpx.Request:
        """The request, with the client's base URL, params (`?model=`) and timeout merged in."""
        return http.build_request(self.method, self.path, content=self.body, headers=dict(self.headers))


def bind_model(http: Http, model: str | None) -> None:
    if model is not None:  # every call names it (`?model=`): the server's default otherwise
        http.params = http.params.merge({"model": model})


def headers(api_key: str | None, timeout_ms: float | None, json_body: bool = False) -> dict[str, str]:
    """A call's headers: its content type, the API key, and the server-side deadline (ms)."""
    found = {"content-type": "application/json"} if json_body else {}
    if api_key:
        found["authorization"] = f"Bearer {api_key}"
    if timeout_ms is not None:
        found["x-request-timeout-ms"] = f"{timeout_ms:g}"
    return found


# -- reading answers --------------------------------------------------------------------------------
def error_of(response: httpx.Response) -> VitapesError:
    """The server's error body, or (a proxy's or uvicorn's plain-text answer) the start of the text."""
    code, message = f"http_{response.status_code}", response.text[:300] or response.reason_phrase
    try:
        body = response.json()
        error = body["error"]
        if isinstance(error, str):  # KServe v2's {"error": "<message>"}, our code beside it (/v2/*)
            code, message = str(body.get("code", code)), error
        else:  # the service's own {"error": {"code", "message"}}
            code, message = str(error["code"]), str(error["message"])
    except (ValueError, KeyError, TypeError):
        pass
    retry = response.headers.get("retry-after")
    return VitapesError(
        response.status_code, code, message, float(retry) if retry and retry.replace(".", "", 1).isdigit() else None
    )


def checked(response: httpx.Response) -> httpx.Response:
    if response.is_error:
        raise error_of(response)
    return response


def parsed(model: type[Model]) -> Callable[[httpx.Response], Model]:
    """A reader of an answer as the schema `model`."""
    return lambda response: model.model_validate_json(checked(response).content)


def _json_dict(response: httpx.Response) -> dict[str, Any]:
    return dict(checked(response).json())


def _content(response: httpx.Response) -> bytes:
    return checked(response).content


def _nothing(response: httpx.Response) -> None:
    checked(response)


# -- the calls --------------------------------------------------------------------------------------
def predict_encoded(api_key: str | None, body: bytes, timeout_ms: float | None) -> Call[PredictResponse]:
    """POST /predict with a body made by `predict_body`."""
    return Call("POST", "/predict", headers(api_key, timeout_ms, json_body=True), parsed(PredictResponse), body)


def predict_pairs(
    api_key: str | None,
    pairs: Sequence[Pair],
    top_k: int,
    matches: int,
    include_embedding: bool,
    timeout_ms: float | None,
    prepared: bool = False,
) -> Call[PredictResponse]:
    return predict_encoded(api_key, predict_body(pairs, top_k, matches, include_embedding, prepared), timeout_ms)


def embed_pairs(
    api_key: str | None, pairs: Sequence[Pair], timeout_ms: float | None, prepared: bool = False
) -> Call[EmbedResponse]:
    hdrs = headers(api_key, timeout_ms, json_body=True)
    return Call("POST", "/embed", hdrs, parsed(EmbedResponse), embed_body(pairs, prepared))


def references(api_key: str | None) -> Call[ReferencesList]:
    return Call("GET", "/references", headers(api_key, None), parsed(ReferencesList))


def add_references(api_key: str | None, items: Sequence[Reference], timeout_ms: float | None) -> Call[ReferencesAdded]:
    hdrs = headers(api_key, timeout_ms, json_body=True)
    return Call("POST", "/references", hdrs, parsed(ReferencesAdded), references_body(items))


def delete_reference(api_key: str | None, ref_id: str) -> Call[None]:
    return Call("DELETE", f"/references/{quote(ref_id)}", headers(api_key, None), _nothing)


def health(api_key: str | None, which: str) -> Call[Health]:
    """GET /health/live or /health/ready (`which`)."""
    return Call("GET", f"/health/{which}", headers(api_key, None), parsed(Health))


def info(api_key: str | None, path: str) -> Call[dict[str, Any]]:
    """A GET whose answer is a JSON object: /stats, /model, /models."""
    return Call("GET", path, headers(api_key, None), _json_dict)


def repository(api_key: str | None, name: str, action: str) -> Call[dict[str, Any]]:
    """POST /v2/repository/models/NAME/load or /unload (`action`)."""
    path = f"/v2/repository/models/{quote(name, safe='')}/{action}"
    return Call("POST", path, headers(api_key, None), _json_dict)


def sensor_frame(api_key: str | None, name: str) -> Call[bytes]:
    return Call("GET", f"/model/sensors/{quote(name, safe='')}", headers(api_key, None), _content)
