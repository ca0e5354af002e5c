"""The page, its examples and the offline docs, served by the app in-process; the client over ASGI."""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path

import pytest

from service.client import AsyncVitapesClient, VitapesError
from service.settings import Settings
from tests.integration.conftest import running_app

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def _outside_urls(html: str) -> list[str]:
    return [u for u in re.findall(r"""(?:src|href)=["']([^"']+)["']""", html) if "://" in u]


async def test_page_and_docs_load_everything_from_the_app(settings_for: Callable[..., Settings]) -> None:
    async with running_app(settings_for()) as (client, _):
        page = await client.get("/")
        assert page.status_code == 200
        assert page.headers["content-type"].startswith("text/html")
        assert page.headers["content-security-policy"].startswith("default-src 'self'")
        assert _outside_urls(page.text) == []
        for asset in ("/static/app.js", "/static/style.css"):
            assert (await client.get(asset)).status_code == 200, asset
        for docs, script in (("/docs", "swagger-ui-bundle.js"), ("/redoc", "redoc.standalone.js")):
            html = await client.get(docs)
            assert html.status_code == 200, docs
            assert "default-src 'self'" in html.headers["content-security-policy"]
            assert f"/docs-assets/{script}" in html.text
            assert _outside_urls(html.text) == [], docs
            js = await client.get(f"/docs-assets/{script}")
            assert js.status_code == 200
            assert len(js.content) > 100_000  # the real bundle, not a stub
        assert (await client.get("/docs-assets/swagger-ui.css")).status_code == 200


async def test_examples_are_served_as_listed(settings_for: Callable[..., Settings]) -> None:
    async with running_app(settings_for()) as (client, _):
        index = (await client.get("/examples/index.json")).json()
        assert index == json.loads((EXAMPLES / "index.json").read_text())
        for entry in index:
            for field, path in entry["files"].items():
                r = await client.get(f"/examples/{path}")
                assert r.status_code == 200, path
                assert r.content == (EXAMPLES / path).read_bytes(), field


async def test_without_examples_the_page_still_works(settings_for: Callable[..., Settings], tmp_path: Path) -> None:
    async with running_app(settings_for(examples_dir=tmp_path / "none")) as (client, _):
        assert (await client.get("/")).status_code == 200
        missing = await client.get("/examples/index.json")
        assert missing.status_code == 404
        assert missing.json()["error"]["code"] == "not_found"


async def test_the_async_client_runs_over_any_httpx_transport(settings_for: Callable[..., Settings]) -> None:
    visual, tactile = EXAMPLES / "synth-glass" / "visual.jpg", EXAMPLES / "synth-glass" / "tactile.png"
    async with running_app(settings_for()) as (http, _):
        client = AsyncVitapesClient(http=http)
        result = await client.predict(visual, tactile, top_k=2, matches=1)
        assert len(result.results[0].predictions["category"]) == 2
        with pytest.raises(VitapesError) as err:
            await client.predict(visual, b"not an image")
        assert (err.value.status, err.value.code) == (400, "bad_image")
