"""CPU time by stage of the request path, summed since the model was loaded: /stats' `cpu_ms`.

Each stage is timed with `time.thread_time()` inside the synchronous code that does it (a decoding
thread's decode, resize and normalise; the parser's JSON and base64; the postprocess thread's
softmax and gallery search), so a figure counts that stage's own work, not whatever else ran on
the core meanwhile. Divided by /stats' `totals.pairs` (bench.saturation takes the difference
between two readings), it says how many milliseconds of CPU each pair costs at each stage: what
the engine leaves to everything around it on a small machine (docs/performance.md).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import ParamSpec, TypeVar

P = ParamSpec("P")
T = TypeVar("T")

# The stages timed here, in the order a pair meets them. The engine's CPU is its threads' (the
# runtime's pool), read by bench.threadcpu from /proc; body reading and HTTP are the event loop's.
STAGES = ("parse", "decode", "resize", "normalise", "postprocess")


class StageCpu:
    """Thread-CPU seconds per stage; safe to add to from any thread."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._seconds = dict.fromkeys(STAGES, 0.0)

    def add(self, stage: str, seconds: float) -> None:
        with self._lock:
            self._seconds[stage] += seconds

    def call(self, stage: str, fn: Callable[P, T], *args: P.args, **kwargs: P.kwargs) -> T:
        """fn(*args, **kwargs), its thread's CPU time added to `stage` (also when it raises)."""
        start = time.thread_time()
        try:
            return fn(*args, **kwargs)
        finally:
            self.add(stage, time.thread_time() - start)

    def snapshot(self) -> dict[str, float]:
        """Milliseconds per stage since the model was loaded."""
        with self._lock:
            return {stage: round(s * 1000, 3) for stage, s in self._seconds.items()}
