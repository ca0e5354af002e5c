"""Heavy and hostile load against a real uvicorn process on 127.0.0.1 (issue 12): large bodies
within a memory budget, an event loop that keeps answering, slow clients, a hung engine, a full
disk, a storm of bad requests. Every load here is bounded in count and time and stops by itself.
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import requests
from websockets.sync.client import connect as ws_connect

from service.client import Pair, stream_message
from service.serving.memory_budget import BODY_MEMORY_FACTOR
from tests.helpers import ROOT, ServerProcess, big_png, open_fds, peer_ports, proc_status_kib, wait_for, wait_until
from tests.support.disk import fill


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


@contextlib.contextmanager
def probing(port: int, path: str, period_s: float = 0.05) -> Iterator[list[float]]:
    """Health probes from their own process (tests/probe.py) while the block runs; the list of
    latencies in ms is filled in when the block ends. A failed probe counts as 10 s."""
    latencies: list[float] = []
    prober = subprocess.Popen(
        [sys.executable, "-m", "tests.probe", str(port), path, str(period_s)],
        cwd=ROOT,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
    )
    try:
        yield latencies
    finally:
        out, _ = prober.communicate(b"", timeout=30)
        latencies.extend(json.loads(out))


@dataclass(frozen=True)
class Answer:
    status_code: int
    headers: dict[str, str]  # lower-case names
    body: bytes

    def json(self) -> Any:
        return json.loads(self.body)


def _post_with(client: str, url: str, body: bytes) -> Answer:
    """POST with one of three clients. urllib and requests write the whole body before they read:
    without a lingering close they saw a reset where httpx read the early 503."""
    headers = {"content-type": "application/json"}
    if client == "urllib":
        request = urllib.request.Request(url, data=body, headers=headers, method="POST")
        try:
            with urllib.request.urlopen(request, timeout=120) as r:
                return Answer(r.status, {k.lower(): v for k, v in r.headers.items()}, r.read())
        except urllib.error.HTTPError as err:
            return Answer(err.code, {k.lower(): v for k, v in err.headers.items()}, err.read())
    if client == "requests":
        r = requests.post(url, data=body, headers=headers, timeout=120)
        return Answer(r.status_code, {k.lower(): v for k, v in r.headers.items()}, r.content)
    h = httpx.post(url, content=body, headers=headers, timeout=120)
    return Answer(h.status_code, dict(h.headers), h.content)


CLIENTS = ("urllib", "requests", "httpx")


def _post_json(url: str, body: bytes, client: str = "httpx") -> Answer:
    """POST from a client thread that yields to the server under test: here both share two cores,
    where in service they would not (each of 40 clients copies its 52 MB body at once)."""
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 10)
    return _post_with(client, url, body)


@pytest.mark.slow
@pytest.mark.timeout(600)  # 40 bodies of 52 MB decoded, each client allowed 120 s
def test_forty_52_mb_bodies_stay_within_the_memory_budget_and_health_stays_fast(
    start_server: Callable[..., ServerProcess], gelsight_frames: np.ndarray
) -> None:
    """The issue's case: 40 concurrent /predict, each two pairs of a legal 9.7 MB PNG (52 MB of JSON),
    sent by urllib, requests and httpx in turn: each reads its answer (200 or 503), none a reset."""
    server = start_server()
    png = big_png(gelsight_frames[3])
    assert 9_500_000 < len(png) < 10 * 1024 * 1024
    body = json.dumps({"pairs": [{"visual": b64(png), "tactile": b64(png)}] * 2}).encode()
    assert len(body) > 50_000_000
    footprint_kib = proc_status_kib(server.proc.pid, "VmHWM")  # loaded and warmed up, before any load
    budget = httpx.get(f"{server.url}/stats").json()["admission"]["budget_bytes"]
    with probing(server.port, "/health/live", period_s=0.02) as probes, ThreadPoolExecutor(40) as pool:
        answers = list(pool.map(lambda i: _post_json(f"{server.url}/predict", body, CLIENTS[i % 3]), range(40)))
    peak_kib = proc_status_kib(server.proc.pid, "VmHWM")
    codes = [r.status_code for r in answers]
    p99 = float(np.percentile(probes, 99))
    print(
        f"\ncodes {sorted(codes)}; peak RSS {peak_kib / 1024:.0f} MiB = footprint {footprint_kib / 1024:.0f} MiB "
        f"+ {(peak_kib - footprint_kib) / 1024:.0f} MiB (budget {budget / 2**20:.0f} MiB); "
        f"/health/live p50 {np.percentile(probes, 50):.1f} ms p99 {p99:.1f} ms max {max(probes):.1f} ms "
        f"over {len(probes)} probes"
    )
    assert set(codes) <= {200, 503}, codes
    assert 200 in codes
    for r in answers:
        if r.status_code == 503:
            assert r.json()["error"]["code"] in {"server_busy", "queue_full"}
            assert int(r.headers["retry-after"]) >= 1
    assert peak_kib * 1024 < footprint_kib * 1024 + budget
    assert len(probes) >= 10
    assert p99 < 100, f"/health/live p99 {p99:.1f} ms while 40 large bodies were served"


STALLED_HEAD = (
    b"POST /predict HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\nContent-Length: 1048576\r\n\r\n"
)


def _open_stalled(port: int, n: int, head: bytes = STALLED_HEAD) -> list[socket.socket]:
    """n connections that send headers announcing a 1 MB body, then nothing."""
    socks = []
    for _ in range(n):
        s = socket.create_connection(("127.0.0.1", port), timeout=10)
        s.sendall(head)
        socks.append(s)
    return socks


def _first_lines_when_closed(socks: list[socket.socket], within_s: float) -> list[bytes | None]:
    """Per socket: the status line of whatever it was answered, once the server closed it; None if
    it was still open after within_s."""
    import selectors

    sel = selectors.DefaultSelector()
    got: dict[int, bytes] = {}
    for i, s in enumerate(socks):
        s.setblocking(False)
        sel.register(s, selectors.EVENT_READ, i)
        got[i] = b""
    closed: dict[int, bytes] = {}
    end = time.monotonic() + within_s
    while len(closed) < len(socks) and time.monotonic() < end:
        for key, _ in sel.select(timeout=0.2):
            i = key.data
            try:
                data = key.fileobj.recv(65536)  # type: ignore[union-attr]
            except (ConnectionResetError, BlockingIOError):
                data = b""
            got[i] += data
            if not data:
                closed[i] = got[i].split(b"\r\n", 1)[0]
                sel.unregister(key.fileobj)
    sel.close()
    return [closed.get(i) for i in range(len(socks))]


@pytest.mark.slow
def test_800_stalled_uploads_are_closed_within_the_body_timeout_and_the_service_stays_ready(
    start_server: Callable[..., ServerProcess],
) -> None:
    server = start_server(VITAPES_BODY_TIMEOUT_S="3", VITAPES_KEEP_ALIVE_S="2")
    pid = server.proc.pid
    fds_idle = open_fds(pid)
    with probing(server.port, "/health/ready", period_s=0.1) as probes:
        socks = _open_stalled(server.port, 800)
        fds_held = open_fds(pid)
        started = time.monotonic()
        lines = _first_lines_when_closed(socks, within_s=3 + 10)
        closed_after_s = time.monotonic() - started
        time.sleep(0.5)  # paces the prober: half a second more of readiness probes after the last close
    for s in socks:
        s.close()
    fds_after = wait_until(
        lambda: (fds := open_fds(pid)) <= fds_idle + 4 and fds,
        timeout=30,
        what=f"the server's open fds to fall back to at most {fds_idle} + 4",
    )
    answers = {line for line in lines if line is not None}
    print(
        f"\nfds idle {fds_idle}, with 800 stalled {fds_held}, after {fds_after}; all closed after "
        f"{closed_after_s:.1f} s; answers {answers}; {len(probes)} readiness probes, "
        f"{sum(p >= 10_000 for p in probes)} failed"
    )
    assert None not in lines, f"{lines.count(None)} of 800 stalled uploads still open"
    assert answers <= {b"HTTP/1.1 408 Request Timeout", b"HTTP/1.1 503 Service Unavailable"}
    assert b"HTTP/1.1 408 Request Timeout" in answers
    assert probes
    assert max(probes) < 10_000, "a readiness probe failed while uploads were stalled"
    assert fds_held <= fds_idle + 800 + 16  # one per connection at most
    assert fds_after <= fds_idle + 4
    assert httpx.get(f"{server.url}/health/ready").status_code == 200


def test_a_stalled_body_gets_408_request_timeout(start_server: Callable[..., ServerProcess]) -> None:
    server = start_server(VITAPES_BODY_TIMEOUT_S="1")
    with socket.create_connection(("127.0.0.1", server.port), timeout=20) as s:
        s.sendall(STALLED_HEAD + b'{"pairs": [')
        answer = b""
        while chunk := s.recv(65536):
            answer += chunk
    head, _, body = answer.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 408")
    assert b"connection: close" in head.lower()
    error = json.loads(body)["error"]
    assert error["code"] == "request_timeout"
    assert "did not arrive within 1 s of its headers" in error["message"]


def test_connections_beyond_the_cap_get_503_and_idle_ones_are_closed(
    start_server: Callable[..., ServerProcess],
) -> None:
    server = start_server(VITAPES_MAX_CONNECTIONS="20", VITAPES_BODY_TIMEOUT_S="4", VITAPES_KEEP_ALIVE_S="1")
    silent = socket.create_connection(("127.0.0.1", server.port), timeout=10)  # sends nothing at all
    half = socket.create_connection(("127.0.0.1", server.port), timeout=10)
    half.sendall(b"POST /predict HTTP/1.1\r\nHost: 127.")  # half a request head, then nothing
    held = _open_stalled(server.port, 30)
    lines = _first_lines_when_closed([*held, silent, half], within_s=4 + 10)
    refused = [line for line in lines[:30] if line == b"HTTP/1.1 503 Service Unavailable"]
    assert None not in lines
    assert len(refused) >= 10  # 30 connections against a cap of 20 (two idle ones among them)
    assert lines[30:] == [b"", b""]  # the idle connections were closed without an answer
    for s in [*held, silent, half]:
        s.close()
    assert httpx.get(f"{server.url}/health/ready").status_code == 200


def _whole_answer(sock: socket.socket) -> bytes:
    chunks = []
    while chunk := sock.recv(65536):
        chunks.append(chunk)
    return b"".join(chunks)


def test_beyond_the_cap_the_answer_is_the_services_json_503(start_server: Callable[..., ServerProcess]) -> None:
    server = start_server(VITAPES_MAX_CONNECTIONS="4", VITAPES_BODY_TIMEOUT_S="20")
    held = _open_stalled(server.port, 4)  # four requests waiting for bodies: the cap is reached
    ports = {s.getsockname()[1] for s in held}
    wait_until(
        lambda: ports <= peer_ports(server.proc.pid, server.port),
        timeout=30,
        what="the server to accept the four stalled connections",
    )
    late = socket.create_connection(("127.0.0.1", server.port), timeout=10)
    late.sendall(b"GET /health/live HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
    head, _, body = _whole_answer(late).partition(b"\r\n\r\n")
    late.close()
    for s in held:
        s.close()
    assert head.startswith(b"HTTP/1.1 503 ")
    assert b"retry-after: 1" in head.lower()
    assert b"content-type: application/json" in head.lower()
    error = json.loads(body)["error"]
    assert error["code"] == "too_many_connections"
    assert "VITAPES_MAX_CONNECTIONS" in error["message"]
    # The four closed connections leave the server's count once it reads their ends: until then a
    # fifth is still one too many (seen on a busy machine), so wait for that, then for ready.
    wait_until(
        lambda: not ports & peer_ports(server.proc.pid, server.port),
        timeout=30,
        what="the server to drop the four closed connections",
    )
    wait_until(
        lambda: httpx.get(f"{server.url}/health/ready").status_code == 200,
        timeout=30,
        what="/health/ready to answer 200 again",
    )


def test_a_hung_engine_call_fails_its_batch_clearly_and_the_service_recovers(
    start_server: Callable[..., ServerProcess], real_pair: tuple[bytes, bytes]
) -> None:
    # 10 ms is far below what 8 pairs of this model (84 GFLOP) can take on any CPU: the call is
    # still running when the watchdog fires, as a hung one would be.
    server = start_server(
        VITAPES_ENGINE_TIMEOUT_S="0.01", VITAPES_MAX_BATCH_SIZE="8", VITAPES_MAX_PAIRS_PER_REQUEST="8"
    )
    v, t = real_pair
    r = httpx.post(f"{server.url}/predict", json={"pairs": [{"visual": b64(v), "tactile": b64(t)}] * 8}, timeout=60)
    assert r.status_code == 503, r.text
    assert r.headers["retry-after"] == "1"
    error = r.json()["error"]
    assert error["code"] == "engine_timeout"
    assert "did not return within 0.01 s" in error["message"]
    assert "watchdog" in error["message"]
    wait_until(
        lambda: httpx.get(f"{server.url}/health/ready").status_code == 200,
        timeout=60,
        what="readiness once the abandoned call returned",
        interval=0.1,
    )
    stats = httpx.get(f"{server.url}/stats").json()["engine"]
    assert (stats["watchdog_timeouts"], stats["abandoned_calls"]) == (1, 0)
    assert "abandoned by the watchdog has returned" in server.log()


@pytest.fixture
def small_disk(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """A real 1 MiB tmpfs: a disk that really fills up (root only; skipped where mount is refused)."""
    import subprocess

    path = tmp_path_factory.mktemp("disk")
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(path)], capture_output=True, check=False
    )
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.decode().strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def test_a_full_disk_answers_507_and_keeps_the_gallery(
    start_server: Callable[..., ServerProcess], small_disk: Path, real_pair: tuple[bytes, bytes]
) -> None:
    server = start_server(VITAPES_DATA_DIR=str(small_disk), VITAPES_API_KEY="k")
    auth = {"Authorization": "Bearer k"}
    v, t = real_pair

    def add(ref_id: str) -> httpx.Response:
        item = {"id": ref_id, "label": "Rubber", "visual": b64(v), "tactile": b64(t)}
        return httpx.post(f"{server.url}/references", json={"items": [item]}, headers=auth, timeout=60)

    assert add("lab/first").status_code == 201
    store = next(small_disk.rglob("references.npz"))
    before = store.read_bytes()
    filler = fill(small_disk)
    full = add("lab/second")
    assert full.status_code == 507, full.text
    assert full.json()["error"]["code"] == "insufficient_storage"
    assert "is full; nothing was changed" in full.json()["error"]["message"]
    deleted = httpx.delete(f"{server.url}/references/lab/first", headers=auth)
    assert deleted.status_code == 507
    assert store.read_bytes() == before
    assert not [p for p in store.parent.iterdir() if p.name != "references.npz"]  # no temporary file left
    ids = [i["id"] for i in httpx.get(f"{server.url}/references").json()["items"]]
    assert "lab/first" in ids
    assert "lab/second" not in ids
    filler.unlink()
    assert add("lab/second").status_code == 201


def test_a_storm_of_bad_requests_does_not_flood_the_log(start_server: Callable[..., ServerProcess]) -> None:
    server = start_server()
    for _ in range(300):  # malformed HTTP: uvicorn logs a warning for each one
        with socket.create_connection(("127.0.0.1", server.port), timeout=10) as s:
            s.sendall(b"NOT HTTP AT ALL\r\n\r\n")
            while s.recv(4096):
                pass
    with httpx.Client(timeout=30) as client:
        for _ in range(300):  # bad images: answered 400, logged not at all
            r = client.post(f"{server.url}/predict", json={"pairs": [{"visual": "AAAA", "tactile": "AAAA"}]})
            assert r.status_code == 400
    assert httpx.get(f"{server.url}/health/ready").status_code == 200
    log = server.log()
    invalid = log.count("Invalid HTTP request received.")
    print(f"\n{invalid} of 300 'Invalid HTTP request' warnings logged; log has {len(log.splitlines())} lines")
    assert 1 <= invalid <= 10
    assert len(log.splitlines()) < 40


def test_clients_that_hang_up_mid_body_leave_no_traceback(
    start_server: Callable[..., ServerProcess], real_pair: tuple[bytes, bytes]
) -> None:
    """A body cut off halfway (the client closes its socket) is the client's business: nothing is
    computed, nothing is logged as an error, and the service goes on."""
    server = start_server()
    v, t = real_pair
    body = json.dumps({"pairs": [{"visual": base64.b64encode(v).decode(), "tactile": base64.b64encode(t).decode()}]})
    head = f"POST /predict HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: {len(body)}\r\n\r\n"
    for _ in range(20):
        with socket.create_connection(("127.0.0.1", server.port), timeout=10) as s:
            s.sendall(head.encode() + body.encode()[: len(body) // 2])
        time.sleep(0.05)  # paces the clients: one hang-up after another, not a flood
    files = {"visual": ("v.jpg", v), "tactile": ("t.png", t)}
    assert httpx.post(f"{server.url}/predict", files=files, timeout=60).status_code == 200
    # Every cut-off body's charge is given back: the server is done with the 20 hang-ups.
    wait_until(
        lambda: httpx.get(f"{server.url}/stats").json()["admission"]["in_flight_bytes"] == 0,
        timeout=30,
        what="the memory budget to hold no bytes in flight",
    )
    log = server.log()
    assert "Traceback" not in log, log[-3000:]
    assert "ERROR" not in log, log[-3000:]


def test_bodies_are_charged_from_their_length_or_as_they_stream(start_server: Callable[..., ServerProcess]) -> None:
    server = start_server(VITAPES_MAX_INFLIGHT_BYTES="3000000")  # room for about 1 MB of body

    def chunks() -> Iterator[bytes]:
        for _ in range(20):
            yield b" " * 100_000  # 2 MB in all, without a Content-Length

    streamed = httpx.post(
        f"{server.url}/predict", content=chunks(), headers={"content-type": "application/json"}, timeout=60
    )
    assert streamed.status_code == 503
    assert streamed.json()["error"]["code"] == "server_busy"
    assert streamed.headers["retry-after"] == "1"
    never = httpx.post(
        f"{server.url}/predict", content=b" " * 2_000_000, headers={"content-type": "application/json"}, timeout=60
    )
    assert never.status_code == 413  # 2 MB would need 6 MB: it could never be admitted
    assert "allows 3000000 for bodies in flight" in never.json()["error"]["message"]
    assert httpx.get(f"{server.url}/stats").json()["admission"]["in_flight_bytes"] == 0


def test_stream_frames_are_charged_to_the_memory_budget_until_answered(
    start_server: Callable[..., ServerProcess], pairs: list[tuple[bytes, bytes]]
) -> None:
    """A /stream message costs what a /predict body of its size does: with room for one frame, a
    burst's frames beyond it are answered dropped (the stream goes on), and every charge comes back."""
    message = stream_message(0, Pair(*pairs[0]), 3, 1, False, None)
    room = int(len(message) * BODY_MEMORY_FACTOR * 1.5)
    server = start_server(VITAPES_MAX_INFLIGHT_BYTES=str(room))
    with ws_connect(f"ws://127.0.0.1:{server.port}/stream", max_size=None) as ws:
        for i in range(5):
            ws.send(stream_message(i, Pair(*pairs[0]), 3, 1, False, None))
        burst = [json.loads(ws.recv(timeout=60)) for _ in range(5)]
        assert [a["id"] for a in burst] == list(range(5))
        assert "results" in burst[0]
        memory = [a for a in burst if "bytes of memory allowed for request bodies" in a.get("reason", "")]
        assert memory, burst  # frame 1 arrived while frame 0 held the room
        ws.send(stream_message(5, Pair(*pairs[0]), 3, 1, False, None))  # alone: it fits again
        assert "results" in json.loads(ws.recv(timeout=60))
    assert wait_for(lambda: httpx.get(f"{server.url}/stats").json()["admission"]["in_flight_bytes"] == 0, 10), (
        httpx.get(f"{server.url}/stats").json()["admission"]
    )
    assert "Traceback" not in server.log()
