"""Measured throughput and latency: Prometheus metrics and the rolling figures behind GET /stats."""

from __future__ import annotations

import threading
import time
from collections import Counter, deque
from typing import Any

import numpy as np
from prometheus_client import CollectorRegistry, Gauge, Histogram, generate_latest
from prometheus_client import Counter as PromCounter

from service.serving.batcher import BatchStats

WINDOWS_S = (10, 60)
LATENCY_SAMPLES = 4096  # percentiles over the most recent requests
SECONDS_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30)


class Metrics:
    def __init__(self, max_batch_size: int) -> None:
        self.started = time.monotonic()
        self.registry = CollectorRegistry()
        self.requests = PromCounter(
            "vitapes_requests", "HTTP requests by endpoint and status", ["endpoint", "status"], registry=self.registry
        )
        self.pairs = PromCounter("vitapes_pairs", "Pairs computed by the engine", registry=self.registry)
        self.batch_size = Histogram(
            "vitapes_batch_size_pairs",
            "Pairs per engine call",
            buckets=tuple(range(1, max_batch_size + 1)),
            registry=self.registry,
        )
        self.queue_seconds = Histogram(
            "vitapes_queue_seconds",
            "Time a request waited for dispatch",
            buckets=SECONDS_BUCKETS,
            registry=self.registry,
        )
        self.inference_seconds = Histogram(
            "vitapes_inference_seconds", "Engine time per batch", buckets=SECONDS_BUCKETS, registry=self.registry
        )
        self.request_seconds = Histogram(
            "vitapes_request_seconds",
            "End-to-end time of model requests",
            ["endpoint"],
            buckets=SECONDS_BUCKETS,
            registry=self.registry,
        )
        self.queue_depth = Gauge(
            "vitapes_queue_depth_pairs", "Pairs waiting in the batcher queue", registry=self.registry
        )
        self._lock = threading.Lock()
        self._events: deque[tuple[float, int]] = deque()  # (monotonic time, pairs) of served requests
        self._total_pairs = 0
        self._total_requests = 0
        self._batches: Counter[int] = Counter()
        self._queue_ms: deque[float] = deque(maxlen=LATENCY_SAMPLES)
        self._inference_ms: deque[float] = deque(maxlen=LATENCY_SAMPLES)
        self._total_ms: deque[float] = deque(maxlen=LATENCY_SAMPLES)

    # -- observers --------------------------------------------------------------------------------
    def observe_batch(self, stats: BatchStats) -> None:
        """Called by the batcher for every dispatched batch."""
        self.batch_size.observe(stats.batch_size)
        self.inference_seconds.observe(stats.inference_ms / 1000)
        for q in stats.queue_ms:
            self.queue_seconds.observe(q / 1000)
        if stats.ok:
            self.pairs.inc(stats.batch_size)
        with self._lock:
            self._batches[stats.batch_size] += 1
            self._inference_ms.append(stats.inference_ms)
            self._queue_ms.extend(stats.queue_ms)

    def observe_request(self, endpoint: str, status: int) -> None:
        self.requests.labels(endpoint=endpoint, status=str(status)).inc()

    def observe_served(self, endpoint: str, pairs: int, total_ms: float) -> None:
        """A model request answered successfully: counts towards pairs/s and requests/s."""
        self.request_seconds.labels(endpoint=endpoint).observe(total_ms / 1000)
        now = time.monotonic()
        with self._lock:
            self._events.append((now, pairs))
            self._total_pairs += pairs
            self._total_requests += 1
            self._total_ms.append(total_ms)
            while self._events and self._events[0][0] < now - max(WINDOWS_S):
                self._events.popleft()

    # -- reports ----------------------------------------------------------------------------------
    def snapshot(self, queue_pairs: int, queue_requests: int, engine: dict[str, Any]) -> dict[str, Any]:
        now = time.monotonic()
        uptime = now - self.started
        with self._lock:
            events = list(self._events)
            batches = dict(sorted(self._batches.items()))
            lat = {
                "queue_ms": _percentiles(self._queue_ms),
                "inference_ms": _percentiles(self._inference_ms),
                "end_to_end_ms": _percentiles(self._total_ms),
            }
            totals = (self._total_pairs, self._total_requests)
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

    def prometheus(self, queue_pairs: int) -> bytes:
        self.queue_depth.set(queue_pairs)
        return generate_latest(self.registry)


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
