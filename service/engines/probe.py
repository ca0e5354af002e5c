"""Measuring which engine is fastest on this machine: the probe behind VITAPES_ENGINE_PROBE.

`auto` opens each combination the selection left standing (runnable here, verified by the bundle),
times it at batch 1 and at the max batch, and serves the one with the most pairs/s at the max batch
among those whose batch-1 latency is within LATENCY_SLACK of the best batch-1 latency: a lone
robot client is not made to wait for throughput it does not need. A runtime that runs streams (the
registry's `Runtime.streams`) is timed twice where VITAPES_ENGINE_WORKERS is not set and each stream
would have 2 cores: with its LATENCY hint (one batch at a time) and with THROUGHPUT streams
(THROUGHPUT_STREAMS batches in flight, each on its share of the cores); the winner's streams become
the batcher's workers. The table is cached in the data
dir, keyed by what decides the figures (CPU model, cores given to the process, the bundle's model
sums, runtime versions, batch size, threads), so a restart on the same machine skips the probe.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from service.engines import registry
from service.engines.base import Engine
from service.settings import Settings, cores_available
from vitapes_bundle.bundle import Bundle

logger = logging.getLogger(__name__)

CACHE_FILE = "engine-probe.json"
THROUGHPUT_STREAMS = 2  # a streams runtime's THROUGHPUT variant in the probe: batches in flight
LATENCY_SLACK = 1.2  # batch-1 latency may be this much above the best one
BATCH1_CALLS = 5  # timed calls per size, after one untimed call (allocation, kernel choice)
MAX_BATCH_CALLS = 3
# Each figure is the fastest of its calls, not their median: the combinations are timed one after
# another, so a burst of other work on the machine (a training run, a test suite) slows whichever
# is being timed; its fastest call is the one least disturbed. With the median, a probe under load
# once kept int8 out as "too slow at batch 1", and the cache kept that choice.
TIMING = "fastest of the calls"  # in the cache key: tables timed otherwise are measured again


@dataclass(frozen=True)
class Measurement:
    runtime: str
    precision: str
    batch1_ms: float  # latency of one pair, one call at a time (what a lone client waits), fastest call
    max_batch_pairs_per_s: float  # throughput at the max batch, `streams` calls in flight, fastest round
    streams: int = 1  # batches in flight: the runtime's THROUGHPUT streams when > 1

    @property
    def label(self) -> str:
        return f"{self.runtime} {self.precision}" + (f" ({self.streams} batches in flight)" if self.streams > 1 else "")


def cpu_model() -> str:
    """The CPU as /proc/cpuinfo (lscpu) names it, with its family, model and stepping: a hypervisor
    may give two generations one name ("AMD EPYC" has been both a Zen and a Zen 3 here), and their
    speeds differ threefold. Else what the platform says."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor() or platform.machine()
    fields: dict[str, str] = {}
    for line in text.splitlines():
        if not line.strip():
            break  # the first processor is enough
        name, _, value = line.partition(":")
        fields.setdefault(name.strip(), value.strip())
    if "model name" not in fields:
        return platform.processor() or platform.machine()
    ids = ", ".join(f"{key} {fields[key]}" for key in ("cpu family", "model", "stepping") if key in fields)
    return f"{fields['model name']} ({ids})" if ids else fields["model name"]


def runtime_versions() -> dict[str, str]:
    """Each installed runtime's version: a new version is measured again."""
    versions = {r.name: r.version() for r in registry.runtimes()}
    return {name: v for name, v in versions.items() if v is not None}


def cache_key(settings: Settings, bundle: Bundle) -> dict[str, Any]:
    """Everything the measured figures depend on; a cached table is used only when all of it matches."""
    files = bundle.manifest.files
    models = bundle.model_files
    return {
        "cpu": cpu_model(),
        "cores": cores_available(),
        "models": {name: files[name].sha256 for name in models if name in files},
        "runtimes": runtime_versions(),
        "max_batch_size": settings.max_batch_size,
        "intra_op_threads": settings.intra_op_threads,
        "engine_workers": settings.engine_workers,
        "timing": TIMING,
    }


MAX_TABLES = 8  # tables kept in the cache: one per bundle (and settings) this data dir has served


def _tables(path: Path) -> list[dict[str, Any]]:
    """The cached tables, one per key; a file of the single-table layout counts as one."""
    cached = json.loads(path.read_text())
    return list(cached["tables"]) if "tables" in cached else [cached]


def read_cache(settings: Settings, key: dict[str, Any]) -> list[Measurement] | None:
    path = settings.data_dir / CACHE_FILE
    try:
        table = next((t for t in _tables(path) if t.get("key") == key), None)
        return None if table is None else [Measurement(**m) for m in table["measurements"]]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def write_cache(settings: Settings, key: dict[str, Any], measurements: list[Measurement]) -> None:
    """Atomically (a crash leaves the old file or none); a read-only data dir only costs a re-probe.
    The table replaces the one of the same model files (a bundle's earlier figures), and keeps the
    other bundles' (a server of several models)."""
    path = settings.data_dir / CACHE_FILE
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    try:
        others = [t for t in _tables(path) if t.get("key", {}).get("models") != key["models"]]
    except (OSError, ValueError, KeyError, TypeError):
        others = []
    tables = [{"key": key, "measurements": [asdict(m) for m in measurements]}, *others][:MAX_TABLES]
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(json.dumps({"tables": tables}, indent=1))
        os.replace(tmp, path)
    except OSError as exc:
        logger.warning("engine probe: could not cache the measurements in %s (%s)", path, exc)


def _inputs(bundle: Bundle, batch: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {k: rng.standard_normal((batch, *t.shape), dtype=np.float32) for k, t in bundle.signature.inputs.items()}


def _fastest_s(engine: Engine, inputs: dict[str, np.ndarray], calls: int) -> float:
    """Seconds of the fastest of `calls` calls (why the fastest: the comment on TIMING)."""
    engine.infer(inputs)  # untimed: first-call allocations and kernel choice
    times = []
    for _ in range(calls):
        start = time.perf_counter()
        engine.infer(inputs)
        times.append(time.perf_counter() - start)
    return min(times)


def _concurrent_fastest_s(engine: Engine, inputs: dict[str, np.ndarray], calls: int, streams: int) -> float:
    """Seconds per round of `streams` calls in flight at once (the batcher's workers), fastest of `calls`."""
    with ThreadPoolExecutor(streams) as pool:
        list(pool.map(lambda _: engine.infer(inputs), range(streams)))  # untimed, as in _fastest_s
        times = []
        for _ in range(calls):
            start = time.perf_counter()
            list(pool.map(lambda _: engine.infer(inputs), range(streams)))
            times.append(time.perf_counter() - start)
    return min(times)


def measure(
    engine: Engine, runtime: str, precision: str, bundle: Bundle, max_batch: int, streams: int = 1
) -> Measurement:
    batch1 = _fastest_s(engine, _inputs(bundle, 1), BATCH1_CALLS)
    inputs = _inputs(bundle, max_batch)
    if streams == 1:
        full = _fastest_s(engine, inputs, MAX_BATCH_CALLS)
    else:
        full = _concurrent_fastest_s(engine, inputs, MAX_BATCH_CALLS, streams)
    return Measurement(runtime, precision, round(batch1 * 1000, 2), round(streams * max_batch / full, 2), streams)


def pick(measurements: list[Measurement]) -> tuple[Measurement, str]:
    """The winner and why: most pairs/s at the max batch, among those within the batch-1 slack."""
    best_batch1 = min(m.batch1_ms for m in measurements)
    eligible = [m for m in measurements if m.batch1_ms <= LATENCY_SLACK * best_batch1]
    winner = max(eligible, key=lambda m: m.max_batch_pairs_per_s)
    excluded = [m.label for m in measurements if m not in eligible]
    why = (
        f"measured: {winner.max_batch_pairs_per_s} pairs/s at the max batch, the most among those whose "
        f"batch-1 latency is within {LATENCY_SLACK}x of the best ({best_batch1} ms)"
    )
    if excluded:
        why += f"; too slow at batch 1: {', '.join(excluded)}"
    return winner, why


def probe(
    candidates: list[tuple[str, str, int]],
    open_one: Callable[[str, str, int], Engine],
    bundle: Bundle,
    max_batch: int,
) -> list[Measurement]:
    """Open and time each candidate (runtime, precision, streams), one at a time: each engine is
    dropped before the next opens, so the probe never holds more than one model's memory (the
    winner is opened again to serve)."""
    measurements = []
    for runtime, precision, streams in candidates:
        start = time.perf_counter()
        engine = open_one(runtime, precision, streams)
        m = measure(engine, runtime, precision, bundle, max_batch, streams)
        del engine
        logger.info(
            "engine probe: %s: %.1f ms at batch 1, %.1f pairs/s at batch %d (%.1f s)",
            m.label,
            m.batch1_ms,
            m.max_batch_pairs_per_s,
            max_batch,
            time.perf_counter() - start,
        )
        measurements.append(m)
    return measurements
