"""Request ids and the access log through a real server: X-Request-ID is taken when valid, made
when missing or invalid, echoed on every answer (errors included), named in the request's log
lines and used as KServe v2's `id` when the request gives none."""

from __future__ import annotations

import re
import time

import httpx

from service.client import Pair, VitapesClient, kserve_body
from tests.helpers import ServerProcess


def test_ids_are_taken_made_and_echoed_on_every_answer(
    shared_server: ServerProcess, real_pair: tuple[bytes, bytes]
) -> None:
    url = shared_server.url
    assert (
        httpx.get(f"{url}/health/live", headers={"X-Request-ID": "robot-7:frame.42"}).headers["x-request-id"]
        == "robot-7:frame.42"
    )
    made = httpx.get(f"{url}/health/live").headers["x-request-id"]
    assert re.fullmatch(r"[0-9a-f]{32}", made)
    for bad in ("x" * 129, "two words", "semi;colon"):
        replaced = httpx.get(f"{url}/health/live", headers={"X-Request-ID": bad}).headers["x-request-id"]
        assert replaced != bad
        assert re.fullmatch(r"[0-9a-f]{32}", replaced)
    error = httpx.post(f"{url}/predict", json={"pairs": []}, headers={"X-Request-ID": "bad-body-1"})
    assert error.status_code == 422
    assert error.headers["x-request-id"] == "bad-body-1"
    missing = httpx.get(f"{url}/nothing-here", headers={"X-Request-ID": "nowhere-1"})
    assert (missing.status_code, missing.headers["x-request-id"]) == (404, "nowhere-1")


def test_the_access_log_and_kserve_name_the_request(
    shared_server: ServerProcess, real_pair: tuple[bytes, bytes]
) -> None:
    url = shared_server.url
    files = {"visual": ("v.jpg", real_pair[0]), "tactile": ("t.png", real_pair[1])}
    answer = httpx.post(f"{url}/predict", files=files, headers={"X-Request-ID": "access-check-1"}, timeout=60)
    assert answer.status_code == 200
    with VitapesClient(url) as client:
        body = kserve_body(client.model(), [Pair(*real_pair)], {"gelsight": client.sensor_frame("gelsight")})
    infer = httpx.post(
        f"{url}/v2/models/vitapes-tag-synth/infer", json=body, headers={"X-Request-ID": "kserve-check-1"}, timeout=60
    )
    assert infer.status_code == 200
    assert infer.json()["id"] == "kserve-check-1"
    given = httpx.post(f"{url}/v2/models/vitapes-tag-synth/infer", json={**body, "id": "mine"}, timeout=60)
    assert given.json()["id"] == "mine"
    time.sleep(0.2)
    lines = [line for line in shared_server.log().splitlines() if "[access-check-1]" in line]
    access = [line for line in lines if "vitapes.access" in line]
    assert len(access) == 1, lines
    assert re.search(
        r"POST /predict 200 model=vitapes-tag-synth:[\w.]+ pairs=1 in=\d+ out=\d+ "
        r"queue_ms=[\d.]+ engine_ms=[\d.]+ total_ms=[\d.]+",
        access[0],
    ), access[0]
