"""Frames prepared by the client (service/client/preparing.py, docs/api.md): through a real server,
the same answers as the server's own decoding, and a clear 422 for a frame that is not prepared."""

from __future__ import annotations

import base64
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

from service.client import AsyncVitapesClient, Pair, VitapesClient, VitapesError
from tests.helpers import ServerProcess
from vitapes_bundle.bundle import load_bundle
from vitapes_bundle.preprocess import prepare_png


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def test_prepared_frames_get_the_answers_of_the_servers_own_decoding(
    shared_server: ServerProcess, pairs: list[tuple[bytes, bytes]]
) -> None:
    batch = [Pair(v, t) for v, t in pairs]
    with VitapesClient(shared_server.url, prepare=False) as plain, VitapesClient(shared_server.url) as client:
        assert client.prepare  # the default where OpenCV and vitapes_bundle import, as here
        served = plain.predict_pairs(batch, include_embedding=True, matches=3).results
        prepared = client.predict_pairs(batch, include_embedding=True, matches=3).results
        embedded = client.embed_pairs(batch).embeddings
    for a, b, e in zip(served, prepared, embedded, strict=True):
        assert a.predictions == b.predictions  # the same pixels reach the engine: the same answer
        assert [m.id for m in a.matches] == [m.id for m in b.matches]
        np.testing.assert_allclose(a.embedding, b.embedding, atol=1e-6)
        np.testing.assert_allclose(e, b.embedding, atol=1e-5)


def test_the_server_skips_the_resize_of_a_prepared_frame(
    shared_server: ServerProcess, pairs: list[tuple[bytes, bytes]]
) -> None:
    stats = f"{shared_server.url}/stats"
    with VitapesClient(shared_server.url) as client:
        client.predict_pairs([Pair(v, t) for v, t in pairs])  # reads /model once, outside the figures
        before = httpx.get(stats).json()["cpu_ms"]
        client.predict_pairs([Pair(v, t) for v, t in pairs] * 2)
        after = httpx.get(stats).json()["cpu_ms"]
    resized = after["resize"] - before["resize"]
    decoded = after["decode"] - before["decode"]
    assert resized < decoded / 10, (resized, decoded)  # 224x224 already: the resize returns at once


async def test_the_async_client_prepares_too(shared_server: ServerProcess, pairs: list[tuple[bytes, bytes]]) -> None:
    v, t = pairs[1]
    async with (
        AsyncVitapesClient(shared_server.url, prepare=False) as plain,
        AsyncVitapesClient(shared_server.url, prepare=True) as client,
    ):
        a = (await plain.predict(v, t, include_embedding=True)).results[0]
        b = (await client.predict(v, t, include_embedding=True)).results[0]
    assert a.predictions == b.predictions
    np.testing.assert_allclose(a.embedding, b.embedding, atol=1e-6)


def test_a_frame_sent_as_prepared_must_be_an_8_bit_png_at_the_input_size(
    shared_server: ServerProcess, pairs: list[tuple[bytes, bytes]], shipped_bundle: Path
) -> None:
    v, t = pairs[1]
    bundle = load_bundle(shipped_bundle)
    good, tactile = prepare_png(v, bundle.visual_spec), prepare_png(t, bundle.tactile_spec)
    wide = cv2.imencode(".png", np.zeros((224, 300, 3), np.uint8))[1].tobytes()
    deep = cv2.imencode(".png", np.zeros((224, 224, 3), np.uint16))[1].tobytes()
    for visual, says in ((v, "this one is JPEG"), (wide, "this one is 224x300 8-bit"), (deep, "224x224 16-bit")):
        body = {"pairs": [{"visual": _b64(visual), "tactile": _b64(tactile)}], "prepared": True}
        r = httpx.post(f"{shared_server.url}/predict", json=body, timeout=60)
        assert r.status_code == 400, r.text
        error = r.json()["error"]
        assert error["code"] == "not_prepared"
        assert "pairs[0].visual" in error["message"]
        assert "224x224 (height x width) 8-bit PNG" in error["message"]
        assert says in error["message"]
    files = {"visual": ("v.png", good, "image/png"), "tactile": ("t.png", tactile, "image/png")}
    m = httpx.post(f"{shared_server.url}/predict", files=files, data={"prepared": "true"}, timeout=60)
    assert m.status_code == 200, m.text  # multipart takes the field too


def test_an_image_the_client_cannot_prepare_goes_as_it_is_and_the_server_names_it(
    shared_server: ServerProcess, pairs: list[tuple[bytes, bytes]]
) -> None:
    v, _ = pairs[0]
    with VitapesClient(shared_server.url, prepare=True) as client, pytest.raises(VitapesError) as caught:
        client.predict(v, b"not an image at all")
    assert caught.value.status == 400
    assert caught.value.code == "bad_image"
    assert "pairs[0].tactile" in caught.value.message
