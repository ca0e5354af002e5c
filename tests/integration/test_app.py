"""The app in-process over ASGI: batching under concurrency, every error mapped, references, auth."""

from __future__ import annotations

import asyncio
import base64
import json
import time
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np
import pytest

from service.settings import Settings
from tests.helpers import encode
from tests.integration.conftest import running_app
from tests.unit.test_preprocess import png_bomb


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


async def test_concurrent_requests_are_batched(
    settings_for: Callable[..., Settings], pair_json: dict[str, str]
) -> None:
    async with running_app(settings_for(max_batch_size=8, max_delay_ms=30), slow_ms=40) as (client, _):
        responses = await asyncio.gather(*(client.post("/predict", json={"pairs": [pair_json]}) for _ in range(12)))
        assert all(r.status_code == 200 for r in responses)
        sizes = [r.json()["timing"]["batch_size"] for r in responses]
        assert max(sizes) > 1
        stats = (await client.get("/stats")).json()
        assert any(int(k) > 1 for k in stats["batches"]["histogram"])
        assert stats["totals"]["pairs"] == 12
        assert stats["batches"]["mean_size"] > 1
        assert stats["throughput"]["last_10s"]["pairs_per_s"] > 0
        assert stats["latency"]["end_to_end_ms"]["count"] == 12


async def test_predict_shape_and_options(settings_for: Callable[..., Settings], pair_json: dict[str, str]) -> None:
    async with running_app(settings_for()) as (client, state):
        r = await client.post(
            "/predict", json={"pairs": [pair_json, pair_json], "top_k": 2, "matches": 3, "include_embedding": True}
        )
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["model"] == {"name": "tiny-test", "version": "0.0.1"}
        res = body["results"][0]
        assert set(res["predictions"]) == {"category", "hardness", "texture"}
        assert len(res["predictions"]["category"]) == 2
        assert len(res["matches"]) == 3
        assert np.linalg.norm(res["embedding"]) == pytest.approx(1.0, abs=1e-5)
        assert body["results"][0]["embedding"] == body["results"][1]["embedding"]
        assert set(body["timing"]) == {"queue_ms", "inference_ms", "total_ms", "batch_size"}
        emb = (await client.post("/embed", json={"pairs": [pair_json]})).json()
        assert emb["dim"] == 32
        assert np.allclose(emb["embeddings"][0], res["embedding"], atol=1e-5)


async def test_multipart_equals_json(
    settings_for: Callable[..., Settings], real_pair: tuple[bytes, bytes], pair_json: dict[str, str]
) -> None:
    async with running_app(settings_for()) as (client, _):
        files = {"visual": ("v.jpg", real_pair[0], "image/jpeg"), "tactile": ("t.png", real_pair[1], "image/png")}
        r = await client.post("/predict", files=files, data={"top_k": "1", "include_embedding": "true"})
        assert r.status_code == 200, r.text
        j = await client.post("/predict", json={"pairs": [pair_json], "top_k": 1, "include_embedding": True})
        assert r.json()["results"][0]["embedding"] == j.json()["results"][0]["embedding"]
        assert len(r.json()["results"][0]["predictions"]["category"]) == 1


def _bad_pair(pair: dict[str, str], **change: str) -> dict[str, Any]:
    return {"pairs": [{**pair, **change}]}


async def _until(condition: Callable[[], bool], timeout_s: float = 10.0) -> None:
    """Wait for the batcher to reach a state, so that a test orders its requests without racing."""
    end = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < end, "the batcher never reached the state this test waits for"
        await asyncio.sleep(0.005)


async def _expect(client: Any, status: int, code: str, **request: Any) -> dict[str, Any]:
    url = request.pop("url", "/predict")
    r = await client.request(request.pop("method", "POST"), url, **request)
    assert r.status_code == status, r.text
    body = r.json()
    # KServe v2 answers as the protocol writes it: the message in `error`, the code beside it
    error = {"code": body["code"], "message": body["error"]} if url.startswith("/v2/") else body["error"]
    assert error["code"] == code
    assert isinstance(error["message"], str)
    assert error["message"]
    assert "Traceback" not in r.text
    return dict(r.headers)


async def test_error_table(
    settings_for: Callable[..., Settings], pair_json: dict[str, str], real_pair: tuple[bytes, bytes]
) -> None:
    jpeg = real_pair[0]
    gif = b"GIF89a\x01\x00\x01\x00\x00\x00\x00;"
    tiff = b"II*\x00\x08\x00\x00\x00" + b"\x00" * 16
    svg = b'<svg xmlns="http://www.w3.org/2000/svg" width="9" height="9"/>'
    big = encode(np.random.default_rng(0).integers(0, 255, (700, 700, 3), np.uint8), ".png")
    settings = settings_for(
        max_image_bytes=1_000_000, max_body_bytes=3_000_000, max_pairs_per_request=2, max_batch_size=2
    )
    files = {"visual": ("v.jpg", jpeg, "image/jpeg"), "tactile": ("t.png", real_pair[1], "image/png")}
    repo = "/v2/repository/models/tiny-test"
    async with running_app(settings) as (client, _):
        cases: list[tuple[int, str, dict[str, Any]]] = [
            (422, "invalid_request", {"json": _bad_pair(pair_json, visual="***not base64***")}),
            # long enough to be lifted out of the body (json_lift), then checked by the decoder
            (422, "invalid_request", {"json": _bad_pair(pair_json, visual="QUJD" * 20_000 + "*")}),
            (422, "invalid_request", {"json": _bad_pair(pair_json, visual="data:image/png;base64,")}),
            (400, "bad_image", {"json": _bad_pair(pair_json, tactile=b64(b"this is not an image"))}),
            (400, "bad_image", {"json": _bad_pair(pair_json, visual=b64(jpeg[: len(jpeg) // 2]))}),
            (422, "invalid_request", {"json": _bad_pair(pair_json, visual="")}),
            (422, "invalid_request", {"json": {"pairs": [pair_json], "include_embedding": 0}}),
            (422, "invalid_request", {"json": {"pairs": [pair_json], "top_k": "3"}}),
            (422, "invalid_request", {"files": files, "data": {"include_embedding": "0"}}),
            (422, "invalid_request", {"files": files, "data": {"top_k": "many"}}),
            (422, "invalid_request", {"files": files, "data": {"colour": "red"}}),
            (
                422,
                "invalid_request",
                {"content": b"garbage", "headers": {"content-type": "multipart/form-data; boundary=x"}},
            ),
            (400, "unsupported_image", {"json": _bad_pair(pair_json, visual=b64(gif))}),
            (400, "unsupported_image", {"json": _bad_pair(pair_json, tactile=b64(tiff))}),
            (400, "unsupported_image", {"json": _bad_pair(pair_json, visual=b64(svg))}),
            (413, "image_too_large", {"json": _bad_pair(pair_json, visual=b64(big))}),
            (413, "image_too_large", {"json": _bad_pair(pair_json, tactile=b64(png_bomb(30000, 30000)))}),
            (413, "too_many_pairs", {"json": {"pairs": [pair_json] * 3}}),
            (
                413,
                "payload_too_large",
                {"content": b"{" + b" " * 3_100_000 + b"}", "headers": {"content-type": "application/json"}},
            ),
            (415, "unsupported_media_type", {"content": b"hello", "headers": {"content-type": "text/plain"}}),
            (422, "invalid_request", {"json": {"pairs": [{"visual": pair_json["visual"]}]}}),
            (422, "invalid_request", {"json": {"pairs": []}}),
            (422, "invalid_request", {"json": {"pairs": [pair_json], "top_k": 0}}),
            (422, "invalid_request", {"content": b"{not json", "headers": {"content-type": "application/json"}}),
            (422, "invalid_request", {"files": {"visual": ("v.jpg", jpeg, "image/jpeg")}}),
            (422, "invalid_request", {"json": {"pairs": [pair_json]}, "headers": {"x-request-timeout-ms": "soon"}}),
            (404, "unknown_reference", {"method": "DELETE", "url": "/references/nope"}),
            (404, "not_found", {"method": "GET", "url": "/nothing-here"}),
            (404, "unknown_model", {"url": "/v2/models/other/infer", "json": {"inputs": []}}),
            # the model repository: a body or a Triton parameter the server does not honour
            (400, "unsupported_request", {"url": f"{repo}/load", "content": b"{not json"}),
            (400, "unsupported_request", {"url": f"{repo}/load", "json": {"parameters": {"config": "{}"}}}),
            (400, "unsupported_request", {"url": f"{repo}/load", "json": {"parameters": {"file:1/model.onnx": ""}}}),
            (
                400,
                "unsupported_request",
                {"url": f"{repo}/unload", "json": {"parameters": {"unload_dependents": True}}},
            ),
        ]
        for status, code, request in cases:
            await _expect(client, status, code, **request)
        headers = await _expect(client, 405, "method_not_allowed", method="PUT", url="/references")
        assert headers["allow"] == "GET, POST"  # both routes of the path, not only the first
        assert (
            await client.post("/predict", files=files, data={"include_embedding": "true", "top_k": "2.0"})
        ).status_code == 200  # JSON's reading of the text: 2.0 is an integer
        assert (await client.get("/health/ready")).status_code == 200
        assert (await client.post("/predict", json={"pairs": [pair_json]})).status_code == 200
        metrics = (await client.get("/metrics")).text
        assert 'vitapes_requests_total{endpoint="/predict",status="400"} 5.0' in metrics


async def test_queue_full_is_503_with_retry_after(
    settings_for: Callable[..., Settings], pair_json: dict[str, str]
) -> None:
    settings = settings_for(max_batch_size=1, max_queue_pairs=1, max_pairs_per_request=1)
    async with running_app(settings, slow_ms=300) as (client, state):
        batcher = state.loaded.batcher
        first = asyncio.ensure_future(client.post("/predict", json={"pairs": [pair_json]}))
        await _until(lambda: batcher.in_flight == 1)
        second = asyncio.ensure_future(client.post("/predict", json={"pairs": [pair_json]}))
        await _until(lambda: batcher.queued_requests + batcher.reserved_pairs == 1)
        headers = await _expect(client, 503, "queue_full", json={"pairs": [pair_json]})
        assert int(headers["retry-after"]) >= 1
        assert (await first).status_code == 200
        assert (await second).status_code == 200


async def test_deadline_passed_is_504_and_not_computed(
    settings_for: Callable[..., Settings], pair_json: dict[str, str]
) -> None:
    async with running_app(settings_for(max_batch_size=1, max_pairs_per_request=1), slow_ms=400) as (client, state):
        first = asyncio.ensure_future(client.post("/predict", json={"pairs": [pair_json]}))
        await _until(lambda: state.loaded.batcher.in_flight == 1)  # the second must wait behind the first
        await _expect(
            client, 504, "deadline_exceeded", json={"pairs": [pair_json]}, headers={"X-Request-Timeout-Ms": "100"}
        )
        assert (await first).status_code == 200
        assert state.loaded.batcher.expired == 1
        assert (await client.get("/stats")).json()["totals"]["pairs"] == 1


async def test_references_crud_and_auth(settings_for: Callable[..., Settings], pair_json: dict[str, str]) -> None:
    async with running_app(settings_for(api_key="s3cret")) as (client, _):
        item = {"id": "my-mug", "label": "Ceramic", **pair_json}
        await _expect(client, 401, "unauthorized", url="/references", json={"items": [item]})
        await _expect(
            client,
            403,
            "forbidden",
            url="/references",
            json={"items": [item]},
            headers={"Authorization": "Bearer wrong"},
        )
        auth = {"Authorization": "Bearer s3cret"}
        r = await client.post("/references", json={"items": [item]}, headers=auth)
        assert r.status_code == 201, r.text
        listing = (await client.get("/references")).json()
        assert {"id": "my-mug", "label": "Ceramic", "source": "runtime"} in listing["items"]
        top = (await client.post("/predict", json={"pairs": [pair_json], "matches": 1})).json()
        assert top["results"][0]["matches"][0]["id"] == "my-mug"  # the very same pair is its own nearest
        assert top["results"][0]["matches"][0]["similarity"] == pytest.approx(1.0, abs=1e-4)
        await _expect(client, 401, "unauthorized", method="DELETE", url="/references/my-mug")
        assert (await client.delete("/references/my-mug", headers=auth)).status_code == 204
        await _expect(client, 404, "unknown_reference", method="DELETE", url="/references/my-mug", headers=auth)
        bundled = listing["items"][0]["id"]
        await _expect(client, 409, "reference_conflict", method="DELETE", url=f"/references/{bundled}", headers=auth)


async def test_health_model_metrics(settings_for: Callable[..., Settings]) -> None:
    async with running_app(settings_for()) as (client, _):
        assert (await client.get("/health/live")).json()["status"] == "live"
        assert (await client.get("/health/ready")).status_code == 200
        model = (await client.get("/model")).json()
        assert model["name"] == "tiny-test"
        assert "files" not in model
        engine = model["engine"]
        assert (engine["runtime"], engine["precision"], engine["verified"]) == ("onnxruntime", "fp32", True)
        assert "no int8 model" in engine["reason"]  # the tiny bundle has none: auto says why it fell back
        assert (await client.get("/stats")).json()["engine"]["reason"] == engine["reason"]
        text = (await client.get("/metrics")).text
        for name in (
            "vitapes_requests_total",
            "vitapes_pairs_total",
            "vitapes_batch_size_pairs_bucket",
            "vitapes_queue_seconds_bucket",
            "vitapes_inference_seconds_bucket",
            "vitapes_queue_depth_pairs",
        ):
            assert name in text


async def test_grey_and_16_bit_images_are_accepted(
    settings_for: Callable[..., Settings], gelsight_frames: np.ndarray
) -> None:
    grey = encode(cv2.cvtColor(gelsight_frames[2], cv2.COLOR_BGR2GRAY), ".png")
    deep = encode(gelsight_frames[2].astype(np.uint16) * 257, ".png")
    async with running_app(settings_for()) as (client, _):
        r = await client.post("/predict", json={"pairs": [{"visual": b64(grey), "tactile": b64(deep)}]})
        assert r.status_code == 200, r.text


async def test_kserve_goes_through_the_same_admission_and_path(
    settings_for: Callable[..., Settings], pair_json: dict[str, str]
) -> None:
    settings = settings_for(max_batch_size=1, max_queue_pairs=1, max_pairs_per_request=1)
    async with running_app(settings, slow_ms=300) as (client, state):
        bundle = state.loaded.bundle
        shape = [1, 3, *bundle.visual_spec.size]
        blob = np.zeros(shape, np.float32).tobytes()
        header = json.dumps(
            {
                "inputs": [
                    {"name": n, "shape": shape, "datatype": "FP32", "parameters": {"binary_data_size": len(blob)}}
                    for n in ("visual", "tactile")
                ],
                "outputs": [{"name": "embedding"}],
            }
        ).encode()
        binary = {"content": header + blob + blob, "headers": {"Inference-Header-Content-Length": str(len(header))}}
        url = f"/v2/models/{bundle.name}/infer"
        batcher = state.loaded.batcher
        first = asyncio.ensure_future(client.post("/predict", json={"pairs": [pair_json]}))
        await _until(lambda: batcher.in_flight == 1)
        second = asyncio.ensure_future(client.post("/predict", json={"pairs": [pair_json]}))
        await _until(lambda: batcher.queued_requests + batcher.reserved_pairs == 1)
        refused = await _expect(client, 503, "queue_full", url=url, **binary)  # refused as /predict is, not parsed
        assert int(refused["retry-after"]) >= 1  # the v2 body keeps the service's headers
        assert (await first).status_code == 200
        assert (await second).status_code == 200
        r = await client.post(url, **binary)
        assert r.status_code == 200, r.text
        await _expect(
            client,
            400,
            "bad_tensor",
            url=url,
            json={
                "inputs": [
                    {"name": n, "shape": shape, "datatype": "FP32", "data": [0.0] * (len(blob) // 4)}
                    for n in ("visual", "tactile")
                ],
                "outputs": [{"name": "nope"}],
            },
        )
        await _expect(
            client,
            422,
            "invalid_request",
            url=url,
            json={"inputs": [{"name": "visual", "shape": [True], "datatype": "FP32"}]},
        )
        stats = (await client.get("/stats")).json()
        assert stats["totals"]["pairs"] == 3  # two /predict and one KServe pair; the refused ones never computed
