from __future__ import annotations

import base64
import time
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest

from service.app import create_app
from service.settings import Settings


@asynccontextmanager
async def running_app(settings: Settings, slow_ms: float = 0.0) -> AsyncIterator[tuple[httpx.AsyncClient, Any]]:
    """The real app in-process (lifespan included); optionally every engine call takes slow_ms longer."""
    app = create_app(settings)
    async with app.router.lifespan_context(app):
        state = app.state.vitapes
        if slow_ms:
            engine = state.loaded.engine
            real = engine.infer

            def slow(inputs: dict[str, Any]) -> dict[str, Any]:
                time.sleep(slow_ms / 1000)  # simulates a slower engine
                return real(inputs)

            state.loaded.batcher._infer = slow
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test", timeout=30) as client:
            yield client, state


@pytest.fixture
def settings_for(tiny_bundle: Path, tmp_path: Path) -> Callable[..., Settings]:
    def make(**kw: Any) -> Settings:
        return Settings(model_dir=tiny_bundle, data_dir=tmp_path / "var", **kw)

    return make


@pytest.fixture
def pair_json(real_pair: tuple[bytes, bytes]) -> dict[str, str]:
    v, t = real_pair
    return {"visual": base64.b64encode(v).decode(), "tactile": base64.b64encode(t).decode()}
