"""No open writes off loopback: a real server bound to 0.0.0.0 (reached on 127.0.0.1) without an
API key refuses gallery writes with 403 naming VITAPES_API_KEY, unless VITAPES_OPEN_WRITES=true;
reads and inference go on. The start-up log says which mode is on."""

from __future__ import annotations

import base64
from collections.abc import Callable

import httpx
import pytest

from tests.helpers import ServerProcess

pytestmark = pytest.mark.slow


def reference(pair: tuple[bytes, bytes]) -> dict[str, object]:
    v, t = (base64.b64encode(x).decode() for x in pair)
    return {"items": [{"id": "lab/open-1", "label": "Glass", "visual": v, "tactile": t}]}


def test_writes_off_loopback_need_the_key_or_open_writes(
    start_server: Callable[..., ServerProcess], real_pair: tuple[bytes, bytes]
) -> None:
    closed = start_server(VITAPES_HOST="0.0.0.0")
    refused = httpx.post(f"{closed.url}/references", json=reference(real_pair), timeout=60)
    assert refused.status_code == 403
    assert refused.json()["error"]["code"] == "forbidden"
    assert "VITAPES_API_KEY" in refused.json()["error"]["message"]
    deleted = httpx.delete(f"{closed.url}/references/lab/open-1", timeout=10)
    assert deleted.status_code == 403
    files = {"visual": ("v.jpg", real_pair[0]), "tactile": ("t.png", real_pair[1])}
    assert httpx.post(f"{closed.url}/predict", files=files, timeout=60).status_code == 200
    assert httpx.get(f"{closed.url}/references", timeout=10).status_code == 200
    assert "writes are refused" in closed.log()
    assert closed.stop() == 0

    keyed = start_server(VITAPES_HOST="0.0.0.0", VITAPES_API_KEY="k")
    auth = {"Authorization": "Bearer k"}
    assert httpx.post(f"{keyed.url}/references", json=reference(real_pair), headers=auth, timeout=60).status_code == 201
    assert httpx.delete(f"{keyed.url}/references/lab/open-1", headers=auth, timeout=10).status_code == 204
    assert keyed.stop() == 0

    opened = start_server(VITAPES_HOST="0.0.0.0", VITAPES_OPEN_WRITES="true")
    assert httpx.post(f"{opened.url}/references", json=reference(real_pair), timeout=60).status_code == 201
    assert "VITAPES_OPEN_WRITES=true" in opened.log()
