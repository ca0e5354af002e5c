"""Request ids and the access log through a real server: X-Request-ID is taken when valid, made
when missing or invalid, echoed on every answer (errors included), named in the request's log
lines and used as KServe v2's `id` when the request gives none."""

from __future__ import annotations

import base64
import json
import re

import httpx
from websockets.sync.client import connect

from service.client import Pair, VitapesClient, kserve_body
from tests.helpers import ServerProcess, wait_until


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

    def named() -> list[str]:
        return [line for line in shared_server.log().splitlines() if "[access-check-1]" in line]

    wait_until(
        lambda: any("vitapes.access" in line for line in named()),
        timeout=30,
        what="the access-log line of request access-check-1",
    )
    lines = named()
    access = [line for line in lines if "vitapes.access" in line]
    assert len(access) == 1, lines
    assert re.search(
        r"POST /predict 200 model=vitapes-tag-synth:[\w.]+ pairs=1 in=\d+ out=\d+ "
        r"queue_ms=[\d.]+ engine_ms=[\d.]+ total_ms=[\d.]+",
        access[0],
    ), access[0]


def test_each_stream_frame_gets_a_request_id_and_an_access_log_line(
    shared_server: ServerProcess, real_pair: tuple[bytes, bytes]
) -> None:
    """A WebSocket frame is logged as an HTTP request is: its own id in its log lines, one access
    line with its status. (An error frame's line is rate-limited with the other error answers'
    lines, so a test cannot count on seeing it.)"""
    good = json.dumps({"id": "frame-ok", "pairs": [_b64_pair(real_pair)]})
    bad = json.dumps({"id": "frame-bad", "pairs": [], "top_k": 1})
    with connect(f"ws://127.0.0.1:{shared_server.port}/stream", max_size=None) as ws:
        ws.send(good)
        assert "results" in json.loads(ws.recv(timeout=60))
        ws.send(bad)
        assert json.loads(ws.recv(timeout=60))["error"]["code"] == "invalid_request"

    answered = re.compile(r"WS /stream 200 model=vitapes-tag-synth:[\w.]+ pairs=1 in=\d+")

    def stream_lines() -> list[str]:
        return [line for line in shared_server.log().splitlines() if "vitapes.access" in line and " /stream " in line]

    wait_until(
        lambda: any(answered.search(line) for line in stream_lines()),
        timeout=30,
        what="the access-log line of the stream's answered frame",
    )
    access = stream_lines()
    ok = [line for line in access if answered.search(line)]
    assert len(ok) == 1, access
    assert re.search(r"\[[0-9a-f]{32}\]", ok[0]), ok  # the frame's own request id


def _b64_pair(pair: tuple[bytes, bytes]) -> dict[str, str]:
    return {"visual": base64.b64encode(pair[0]).decode(), "tactile": base64.b64encode(pair[1]).decode()}
