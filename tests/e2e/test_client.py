"""service.client against a real server: every call, sync and async, and errors carrying the
server's status, code and message."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import httpx
import numpy as np
import pytest

from service.client import AsyncVitapesClient, Pair, Reference, VitapesClient, VitapesError, kserve_body
from tests.helpers import ROOT, ServerProcess

EXAMPLES = ROOT / "examples"
GLASS = (EXAMPLES / "synth-glass" / "visual.jpg", EXAMPLES / "synth-glass" / "tactile.png")
PRESS = (EXAMPLES / "taxim-press-3" / "visual.jpg", EXAMPLES / "taxim-press-3" / "tactile.png")


def test_predict_embed_and_read_calls(shared_server: ServerProcess) -> None:
    with VitapesClient(shared_server.url) as client:
        assert client.live().status == "live"
        assert client.ready().status == "ready"
        model = client.model()
        one = client.predict(*GLASS, top_k=2, matches=4, include_embedding=True)
        two = client.predict_pairs([Pair(*GLASS), Pair(PRESS[0].read_bytes(), PRESS[1].read_bytes())])
        emb = client.embed(*GLASS)
        refs = client.references()
        stats = client.stats()
    result = one.results[0]
    assert one.model.name == model["name"]
    assert set(result.predictions) == {h["name"] for h in model["outputs"]["heads"]}
    assert all(len(ranked) == 2 for ranked in result.predictions.values())
    assert len(result.matches) == 4
    assert result.matches[0].similarity >= result.matches[-1].similarity
    assert len(two.results) == 2
    assert two.timing.batch_size >= 2  # a request's pairs ride in one batch
    assert emb.dim == model["outputs"]["embedding"]["dim"]
    assert result.embedding is not None
    np.testing.assert_allclose(emb.embeddings[0], result.embedding, atol=2e-3)
    assert refs.count == len(refs.items) == model["references"]
    assert stats["totals"]["pairs"] >= 4


async def test_async_client_makes_the_same_calls(shared_server: ServerProcess) -> None:
    async with AsyncVitapesClient(shared_server.url) as client:
        assert (await client.ready()).status == "ready"
        pred = await client.predict(*GLASS, top_k=1)
        emb = await client.embed_pairs([Pair(*GLASS), Pair(*PRESS)])
        assert (await client.references()).count > 0
        assert "throughput" in await client.stats()
        assert (await client.model())["name"] == pred.model.name
    with VitapesClient(shared_server.url) as sync_client:
        expected = sync_client.predict(*GLASS, top_k=1).results[0].predictions
    assert pred.results[0].predictions["category"][0].label == expected["category"][0].label
    assert len(emb.embeddings) == 2


def test_errors_carry_the_servers_status_code_and_message(
    shared_server: ServerProcess, gelsight_frames: np.ndarray
) -> None:
    from PIL import Image

    gif = Path(shared_server.log_path).with_suffix(".gif")
    Image.fromarray(np.ascontiguousarray(gelsight_frames[2][:, :, ::-1])).save(gif, format="GIF")
    with VitapesClient(shared_server.url) as client:
        with pytest.raises(VitapesError) as bad:
            client.predict(GLASS[0], gif)
        with pytest.raises(VitapesError) as too_many:
            client.predict_pairs([Pair(*GLASS)] * 9)
        with pytest.raises(VitapesError) as unknown:
            client.delete_reference("no/such-reference")
    assert (bad.value.status, bad.value.code) == (400, "unsupported_image")
    assert "pairs[0].tactile" in bad.value.message
    assert (too_many.value.status, too_many.value.code) == (413, "too_many_pairs")
    assert (unknown.value.status, unknown.value.code) == (404, "unknown_reference")
    assert str(unknown.value).startswith("404 unknown_reference: ")


def test_references_add_and_delete_with_the_api_key(start_server: Callable[..., ServerProcess]) -> None:
    server = start_server(VITAPES_API_KEY="secret")
    item = Reference("lab/glass-1", "Glass", *GLASS)
    with VitapesClient(server.url) as anonymous, pytest.raises(VitapesError) as refused:
        anonymous.add_references([item])
    assert (refused.value.status, refused.value.code) == (401, "unauthorized")
    with VitapesClient(server.url, api_key="secret") as client:
        before = client.references().count
        added = client.add_references([item])
        assert added.added == ["lab/glass-1"]
        assert added.count == before + 1
        assert client.predict(*GLASS, matches=1).results[0].matches[0].id == "lab/glass-1"
        with pytest.raises(VitapesError) as twice:
            client.add_references([item])
        assert (twice.value.status, twice.value.code) == (409, "reference_conflict")
        client.delete_reference("lab/glass-1")
        assert "lab/glass-1" not in [r.id for r in client.references().items]


def test_kserve_body_reproduces_predict(shared_server: ServerProcess) -> None:
    """The CLI the README uses to make infer.json, then the KServe endpoint with it."""
    out = subprocess.run(
        [sys.executable, "-m", "service.client", "kserve-body", *map(str, GLASS), "--url", shared_server.url],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    )
    body = json.loads(out.stdout)
    with VitapesClient(shared_server.url) as client:
        info = client.model()
        reference = info["preprocess"].get("tactile_reference")  # difference frames: the frame subtracted
        frames = {reference["trained_on"]: client.sensor_frame(reference["trained_on"])} if reference else None
        assert body == kserve_body(info, [Pair(*GLASS)], frames)
        name = client.model()["name"]
        pred = client.predict(*GLASS, include_embedding=True).results[0]
    r = httpx.post(f"{shared_server.url}/v2/models/{name}/infer", json=body, timeout=60)
    assert r.status_code == 200, r.text
    emb = np.array(next(o["data"] for o in r.json()["outputs"] if o["name"] == "embedding"))
    assert float(np.dot(emb / np.linalg.norm(emb), pred.embedding)) > 0.99
