"""Heavy and hostile load against a real uvicorn process on 127.0.0.1 (issue 12): large bodies
within a memory budget, an event loop that keeps answering, slow clients, a hung engine, a full
disk, a storm of bad requests. Every load here is bounded in count and time and stops by itself.
"""

from __future__ import annotations

import base64
import json
import socket
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import httpx
import numpy as np
import pytest

from tests.helpers import ServerProcess, big_png, open_fds, proc_status_kib


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


@contextmanager
def probing(url: str, period_s: float = 0.05) -> Iterator[list[float]]:
    """GET url on a fresh connection every period_s (as a kubelet probe does) while the block runs;
    yields the list of latencies in ms, filled in as it goes. A failed probe counts as 10 s."""
    latencies: list[float] = []
    stop = threading.Event()

    def loop() -> None:
        while not stop.is_set():
            started = time.monotonic()
            try:
                ok = httpx.get(url, timeout=10).status_code == 200
            except httpx.HTTPError:
                ok = False
            latencies.append((time.monotonic() - started) * 1000 if ok else 10_000.0)
            stop.wait(period_s)

    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    try:
        yield latencies
    finally:
        stop.set()
        thread.join(15)


def _post_json(url: str, body: bytes) -> httpx.Response:
    return httpx.post(url, content=body, headers={"content-type": "application/json"}, timeout=120)


@pytest.mark.slow
def test_forty_52_mb_bodies_stay_within_the_memory_budget_and_health_stays_fast(
        start_server: Callable[..., ServerProcess], gelsight_frames: np.ndarray) -> None:
    """The issue's case: 40 concurrent /predict, each two pairs of a legal 9.7 MB PNG (52 MB of JSON)."""
    server = start_server()
    png = big_png(gelsight_frames[3])
    assert 9_500_000 < len(png) < 10 * 1024 * 1024
    body = json.dumps({"pairs": [{"visual": b64(png), "tactile": b64(png)}] * 2}).encode()
    assert len(body) > 50_000_000
    footprint_kib = proc_status_kib(server.proc.pid, "VmHWM")  # loaded and warmed up, before any load
    budget = httpx.get(f"{server.url}/stats").json()["admission"]["budget_bytes"]
    with probing(f"{server.url}/health/live") as probes, ThreadPoolExecutor(40) as pool:
        answers = list(pool.map(lambda _: _post_json(f"{server.url}/predict", body), range(40)))
    peak_kib = proc_status_kib(server.proc.pid, "VmHWM")
    codes = [r.status_code for r in answers]
    p99 = float(np.percentile(probes, 99))
    print(f"\ncodes {sorted(codes)}; peak RSS {peak_kib / 1024:.0f} MiB = footprint {footprint_kib / 1024:.0f} MiB "
          f"+ {(peak_kib - footprint_kib) / 1024:.0f} MiB (budget {budget / 2**20:.0f} MiB); "
          f"/health/live p50 {np.percentile(probes, 50):.1f} ms p99 {p99:.1f} ms max {max(probes):.1f} ms "
          f"over {len(probes)} probes")
    assert set(codes) <= {200, 503}, codes
    assert 200 in codes
    for r in answers:
        if r.status_code == 503:
            assert r.json()["error"]["code"] in {"server_busy", "queue_full"}
            assert int(r.headers["retry-after"]) >= 1
    assert peak_kib * 1024 < footprint_kib * 1024 + budget
    assert len(probes) >= 10
    assert p99 < 100, f"/health/live p99 {p99:.1f} ms while 40 large bodies were served"
