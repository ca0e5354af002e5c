"""Measured throughput and latency: Prometheus metrics and the rolling figures behind GET /stats."""

from __future__ import annotations

import threading
import time
from collections import Counter, deque
from typing import Any

import numpy as np
from prometheus_client import (
    CollectorRegistry,
    Gauge,
    GCCollector,
    Histogram,
    PlatformCollector,
    ProcessCollector,
    generate_latest,
)
from prometheus_client import Counter as PromCounter

from service.serving.batcher import BatchStats

WINDOWS_S = (10, 60)
LATENCY_SAMPLES = 4096  # percentiles over the most recent requests
SECONDS_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30)


class _Rolling:
    """One model's recent requests and batches: what /stats reports for it."""

    def __init__(self) -> None:
        self.events: deque[tuple[float, int]] = deque()  # (monotonic time, pairs) of served requests
        self.total_pairs = 0
        self.total_requests = 0
        self.batches: Counter[int] = Counter()
        self.queue_ms: deque[float] = deque(maxlen=LATENCY_SAMPLES)
        self.inference_ms: deque[float] = deque(maxlen=LATENCY_SAMPLES)
        self.total_ms: deque[float] = deque(maxlen=LATENCY_SAMPLES)


class Metrics:
    """Prometheus metrics (model requests, batches and queues labelled by `model`) and, per model,
    the rolling figures of /stats."""

    def __init__(self, max_batch_size: int) -> None:
        self.started = time.monotonic()
        self.registry = _registry()
        self.requests = PromCounter(
            "vitapes_requests", "HTTP requests by endpoint and status", ["endpoint", "status"], registry=self.registry
        )
        self.pairs = PromCounter("vitapes_pairs", "Pairs computed by the engine", ["model"], registry=self.registry)
        self.batch_size = Histogram(
            "vitapes_batch_size_pairs",
            "Pairs per engine call",
            ["model"],
            buckets=tuple(range(1, max_batch_size + 1)),
            registry=self.registry,
        )
        self.queue_seconds = Histogram(
            "vitapes_queue_seconds",
            "Time a request waited for dispatch",
            ["model"],
            buckets=SECONDS_BUCKETS,
            registry=self.registry,
        )
        self.inference_seconds = Histogram(
            "vitapes_inference_seconds",
            "Engine time per batch",
            ["model"],
            buckets=SECONDS_BUCKETS,
            registry=self.registry,
        )
        self.request_seconds = Histogram(
            "vitapes_request_seconds",
            "End-to-end time of model requests",
            ["endpoint", "model"],
            buckets=SECONDS_BUCKETS,
            registry=self.registry,
        )
        self.queue_depth = Gauge(
            "vitapes_queue_depth_pairs", "Pairs waiting in the batcher queue", ["model"], registry=self.registry
        )
        self._lock = threading.Lock()
        self._models: dict[str, _Rolling] = {}

    def add_model(self, model: str) -> None:
        """Make a model's series (at zero) as it loads, so a scraper sees them before its first request."""
        for metric in (self.pairs, self.batch_size, self.queue_seconds, self.inference_seconds, self.queue_depth):
            metric.labels(model=model)

    def _rolling(self, model: str) -> _Rolling:
        return self._models.setdefault(model, _Rolling())

    # -- observers --------------------------------------------------------------------------------
    def observe_batch(self, stats: BatchStats, model: str) -> None:
        """Called by a model's batcher for every dispatched batch."""
        self.batch_size.labels(model=model).observe(stats.batch_size)
        self.inference_seconds.labels(model=model).observe(stats.inference_ms / 1000)
        for q in stats.queue_ms:
            self.queue_seconds.labels(model=model).observe(q / 1000)
        if stats.ok:
            self.pairs.labels(model=model).inc(stats.batch_size)
        with self._lock:
            r = self._rolling(model)
            r.batches[stats.batch_size] += 1
            r.inference_ms.append(stats.inference_ms)
            r.queue_ms.extend(stats.queue_ms)

    def observe_request(self, endpoint: str, status: int) -> None:
        self.requests.labels(endpoint=endpoint, status=str(status)).inc()

    def observe_served(self, endpoint: str, pairs: int, total_ms: float, model: str) -> None:
        """A model request answered successfully: counts towards its model's pairs/s and requests/s."""
        self.request_seconds.labels(endpoint=endpoint, model=model).observe(total_ms / 1000)
        now = time.monotonic()
        with self._lock:
            r = self._rolling(model)
            r.events.append((now, pairs))
            r.total_pairs += pairs
            r.total_requests += 1
            r.total_ms.append(total_ms)
            while r.events and r.events[0][0] < now - max(WINDOWS_S):
                r.events.popleft()

    # -- reports ----------------------------------------------------------------------------------
    def snapshot(self, model: str, queue_pairs: int, queue_requests: int, engine: dict[str, Any]) -> dict[str, Any]:
        """One model's figures: throughput over 10 s, 60 s and since start, batches, latencies."""
        now = time.monotonic()
        uptime = now - self.started
        with self._lock:
            r = self._rolling(model)
            events = list(r.events)
            batches = dict(sorted(r.batches.items()))
            lat = {
                "queue_ms": _percentiles(r.queue_ms),
                "inference_ms": _percentiles(r.inference_ms),
                "end_to_end_ms": _percentiles(r.total_ms),
            }
            totals = (r.total_pairs, r.total_requests)
        throughput = {}
        for w in WINDOWS_S:
            span = min(w, uptime) or 1e-9
            recent = [p for t, p in events if t >= now - w]
            throughput[f"last_{w}s"] = {
                "pairs_per_s": round(sum(recent) / span, 3),
                "requests_per_s": round(len(recent) / span, 3),
            }
        throughput["since_start"] = {
            "pairs_per_s": round(totals[0] / max(uptime, 1e-9), 3),
            "requests_per_s": round(totals[1] / max(uptime, 1e-9), 3),
        }
        n_batches = sum(batches.values())
        return {
            "uptime_s": round(uptime, 3),
            "totals": {"pairs": totals[0], "requests": totals[1], "batches": n_batches},
            "throughput": throughput,
            "batches": {
                "histogram": {str(k): v for k, v in batches.items()},
                "mean_size": round(sum(k * v for k, v in batches.items()) / n_batches, 3) if n_batches else 0.0,
            },
            "latency": lat,
            "queue": {"pairs": queue_pairs, "requests": queue_requests},
            "engine": engine,
        }

    def prometheus(self, queue_pairs: dict[str, int]) -> bytes:
        for model, pairs in queue_pairs.items():
            self.queue_depth.labels(model=model).set(pairs)
        return generate_latest(self.registry)


def _registry() -> CollectorRegistry:
    """A registry of this instance's own (tests build many apps in one process, and the global REGISTRY
    would refuse the second app's metrics), with the process, platform and GC collectors that the
    global one gets by default: without them /metrics has no resident memory, CPU or open files."""
    registry = CollectorRegistry()
    ProcessCollector(registry=registry)
    PlatformCollector(registry=registry)
    GCCollector(registry=registry)
    return registry


def _percentiles(samples: deque[float]) -> dict[str, float | int]:
    if not samples:
        return {"count": 0, "p50": 0.0, "p90": 0.0, "p95": 0.0, "p99": 0.0, "mean": 0.0}
    arr = np.fromiter(samples, float)
    p50, p90, p95, p99 = np.percentile(arr, [50, 90, 95, 99])
    return {
        "count": len(arr),
        "p50": round(float(p50), 3),
        "p90": round(float(p90), 3),
        "p95": round(float(p95), 3),
        "p99": round(float(p99), 3),
        "mean": round(float(arr.mean()), 3),
    }
