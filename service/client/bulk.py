"""What the client's bulk commands share (`embed-dataset`, `predict-recording`): how hard to push the
server (requests of a full batch, two per engine worker in flight), retrying a full queue, the
sensor a pair names, and a progress bar on stderr."""

from __future__ import annotations

import asyncio
import sys
import time
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeVar

import httpx

from service.client.calls import headers
from service.client.values import VitapesError

if TYPE_CHECKING:
    from service.client.async_client import AsyncVitapesClient

__all__ = ["Plan", "Progress", "plan_for", "plan_requests", "retrying", "unknown_sensor"]

T = TypeVar("T")
IN_FLIGHT_PER_WORKER = 2  # requests in flight per engine worker: one computed, one decoded and queued behind it
RETRY_STATUSES = (503, 504)  # a full queue, a busy server, a deadline passed in the queue: worth another try
MAX_ATTEMPTS = 6


@dataclass(frozen=True)
class Plan:
    pairs_per_request: int
    concurrency: int  # requests in flight


def plan_requests(
    engine: Mapping[str, Any],
    max_pairs: int | None,
    concurrency: int | None = None,
    pairs_per_request: int | None = None,
) -> Plan:
    """From the server's batcher (`engine` of GET /stats: max_batch_size, workers, max_queue_pairs)
    and its pairs-per-request limit (`max_pairs`): requests of a full batch (a request's pairs
    stay together, so one fills an engine call), IN_FLIGHT_PER_WORKER per engine worker in flight
    (while a batch is computed the next is already decoded and queued, so the engine never waits
    for the network), no more than the queue holds (beyond it: 503 queue_full). Given values win."""
    batch = pairs_per_request or min(int(engine.get("max_batch_size", 8)), max_pairs or 1 << 30)
    if concurrency is None:
        concurrency = IN_FLIGHT_PER_WORKER * int(engine.get("workers", 1))
        queue = engine.get("max_queue_pairs")
        concurrency = max(1, min(concurrency, int(queue) // batch)) if queue else concurrency
    return Plan(batch, concurrency)


async def plan_for(client: AsyncVitapesClient, model: str, concurrency: int | None, batch: int | None) -> Plan:
    """plan_requests for `model` of the server `client` talks to (its GET /stats and openapi.json)."""
    stats = await client.stats()
    engine = stats.get("models", {}).get(model, stats).get("engine", {})
    return plan_requests(engine, await _max_pairs(client), concurrency, batch)


async def _max_pairs(client: AsyncVitapesClient) -> int | None:
    """VITAPES_MAX_PAIRS_PER_REQUEST of the server, which its openapi.json gives as `maxItems`."""
    try:
        spec = (await client.http.get("/openapi.json", headers=headers(client.api_key, None))).json()
        return int(spec["components"]["schemas"]["PredictRequest"]["properties"]["pairs"]["maxItems"])
    except (httpx.HTTPError, ValueError, KeyError, TypeError):
        return None  # then the max batch size, which it never exceeds


async def retrying(send: Callable[[], Awaitable[T]]) -> T:
    """`send()`, again after a 503 or 504 (after Retry-After, else a growing pause)."""
    for attempt in range(1, MAX_ATTEMPTS):
        try:
            return await send()
        except VitapesError as err:
            if err.status not in RETRY_STATUSES:
                raise
            await asyncio.sleep(err.retry_after_s or min(attempt, 5))
    return await send()


def unknown_sensor(info: Mapping[str, Any], name: str | None) -> str | None:
    """Why the model of `info` (GET /model) cannot take pairs of sensor `name`, or None when it can
    (any name goes to a model that takes tactile frames as they are: it is not sent to it)."""
    known = info.get("sensors", [])
    if not info.get("preprocess", {}).get("tactile_reference") or name is None or name in known:
        return None
    return (
        f"the pairs are of sensor {name!r}, whose no-contact frame the server lacks (it has: "
        f"{', '.join(known)}); put {name}.png in VITAPES_SENSOR_FRAMES, or pass --sensor"
    )


class Progress:
    """tqdm's bar on stderr when tqdm is installed, else a line rewritten at most once a second."""

    def __init__(self, total: int, desc: str, enabled: bool, unit: str = "pair") -> None:
        self.total, self.desc, self.enabled, self.done = total, desc, enabled and total > 0, 0
        self.unit = unit
        self.start = self.shown = time.perf_counter()
        self.bar: Any = None
        if self.enabled:
            try:
                from tqdm import tqdm

                self.bar = tqdm(total=total, desc=desc, unit=unit, file=sys.stderr)
            except ImportError:
                pass

    def advance(self, n: int) -> None:
        self.done += n
        if self.bar is not None:
            self.bar.update(n)
        elif self.enabled and (time.perf_counter() - self.shown >= 1 or self.done == self.total):
            self.shown = time.perf_counter()
            rate = self.done / max(self.shown - self.start, 1e-9)
            sys.stderr.write(f"\r{self.desc}: {self.done}/{self.total} {self.unit}s, {rate:.1f} {self.unit}s/s ")
            sys.stderr.flush()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        elif self.enabled:
            sys.stderr.write("\n")
