"""The typed client's preparing (service/client/preparing.py) against fake servers: what it sends,
a server from before `prepared`, and a swap to another input size between /model and the request."""

from __future__ import annotations

import base64
import json
from typing import Any

import cv2
import httpx
import numpy as np

from service.client import Pair, VitapesClient
from tests.helpers import ROOT
from vitapes_bundle.bundle import load_bundle

EXAMPLE = ROOT / "examples" / "taxim-press-3"
ANSWER = {
    "model": {"name": "fake", "version": "1"},
    "results": [{"predictions": {}, "matches": [], "embedding": None}],
    "timing": {"queue_ms": 0, "inference_ms": 0, "total_ms": 0, "batch_size": 1},
}


def _model(size: int = 224) -> dict[str, Any]:
    info = load_bundle(ROOT / "models" / "vitapes-tag-synth").public_info()
    for entry in info["inputs"].values():
        if entry is not None:
            entry["size"] = [size, size]
    return info


def _sizes(body: dict[str, Any]) -> list[tuple[int, ...]]:
    images = [base64.b64decode(body["pairs"][0][f]) for f in ("visual", "tactile")]
    return [cv2.imdecode(np.frombuffer(i, np.uint8), cv2.IMREAD_UNCHANGED).shape for i in images]


def _client(handler: Any) -> VitapesClient:
    return VitapesClient(http=httpx.Client(base_url="http://fake", transport=httpx.MockTransport(handler)))


def _pair() -> Pair:
    return Pair(EXAMPLE / "visual.jpg", EXAMPLE / "tactile.png")


def test_a_server_from_before_prepared_gets_the_images_as_they_are_from_then_on() -> None:
    sent: list[dict[str, Any]] = []

    def old_server(request: httpx.Request) -> httpx.Response:
        if request.url.path == "/model":
            return httpx.Response(200, json=_model())
        body = json.loads(request.content)
        sent.append(body)
        if "prepared" in body:  # its schema forbids a field it does not know
            error = {"code": "invalid_request", "message": "prepared: Extra inputs are not permitted"}
            return httpx.Response(422, json={"error": error})
        return httpx.Response(200, json=ANSWER)

    with _client(old_server) as client:
        client.predict_pairs([_pair()])
        client.predict_pairs([_pair()])
    assert [("prepared" in b) for b in sent] == [True, False, False]
    assert _sizes(sent[0]) == [(224, 224, 3)] * 2
    assert _sizes(sent[1]) == [(240, 320, 3)] * 2  # the example files as they are


def test_a_swap_to_another_input_size_makes_the_client_read_model_again() -> None:
    served = {"size": 224}
    sizes: list[list[tuple[int, ...]]] = []

    def swapping_server(request: httpx.Request) -> httpx.Response:
        if request.url.path == "/model":
            return httpx.Response(200, json=_model(served["size"]))
        body = json.loads(request.content)
        sizes.append(_sizes(body))
        if sizes[-1][0][:2] != (served["size"], served["size"]):
            error = {"code": "not_prepared", "message": "pairs[0].visual: a prepared frame is a 160x160 ..."}
            return httpx.Response(400, json={"error": error})
        return httpx.Response(200, json=ANSWER)

    with _client(swapping_server) as client:
        client.predict_pairs([_pair()])
        served["size"] = 160  # another version, another input size
        client.predict_pairs([_pair()])
    assert [s[0][:2] for s in sizes] == [(224, 224), (224, 224), (160, 160)]
