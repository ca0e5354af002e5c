"""Running the engine's `infer` for the batcher: the slots shared across models, the threads, the watchdog.

- infer runs in a thread pool, not on the event loop: ONNX Runtime releases the GIL, and the loop
  must keep answering (and refusing) requests while a batch computes.
- The engine slots are shared by the batchers of every model a server serves, first come first
  served: the cores are not the models' to split, and a model served with more workers widens them.
- A watchdog: an engine call that has not returned engine_timeout_s after it started fails its
  batch with EngineTimeout (waiting for a slot does not count: that is another model's time). Its
  thread cannot be stopped, so it is abandoned: later batches run in a fresh pool, and
  `abandoned_calls` (readiness reads it) counts those still running.
- Every output must have one row per input pair; an engine that breaks this fails the batch
  rather than hand a request another request's rows.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from service.errors import EngineFailed, EngineTimeout
from service.serving.threads import name_os_thread

logger = logging.getLogger(__name__)

InferFn = Callable[[dict[str, np.ndarray]], dict[str, np.ndarray]]


class EngineSlots:
    """Engine calls that may run at once, shared by the batchers of every model a server serves:
    the cores are not the models' to split. FIFO (asyncio.Semaphore is fair). Event loop only."""

    def __init__(self, slots: int = 1) -> None:
        if slots < 1:
            raise ValueError("an engine needs at least 1 slot")
        self.slots = slots
        self.busy = 0
        self._semaphore = asyncio.Semaphore(slots)

    def widen(self, slots: int) -> None:
        """At least `slots` slots from now on (a model served with more workers than the others)."""
        for _ in range(slots - self.slots):
            self._semaphore.release()
        self.slots = max(self.slots, slots)

    async def acquire(self) -> None:
        await self._semaphore.acquire()
        self.busy += 1

    def release(self) -> None:
        self.busy -= 1
        self._semaphore.release()


class EngineRunner:
    """One model's engine calls: `workers` threads at a time, each watched for engine_timeout_s."""

    def __init__(self, infer: InferFn, *, workers: int = 1, engine_timeout_s: float | None = None) -> None:
        if workers < 1:
            raise ValueError("workers must be >= 1")
        if engine_timeout_s is not None and engine_timeout_s <= 0:
            raise ValueError("engine_timeout_s must be > 0 (or None: no watchdog)")
        self.infer = infer  # read at each call: a test may slow it down after start
        self.workers = workers
        self.engine_timeout_s = engine_timeout_s
        self.watchdog_timeouts = 0  # engine calls that passed engine_timeout_s
        self.abandoned_calls = 0  # of those, the ones still running
        self._executor: ThreadPoolExecutor | None = None

    def start(self) -> None:
        self._executor = self._new_executor()

    def shutdown(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=False, cancel_futures=True)

    async def call(self, inputs: dict[str, np.ndarray], pairs: int) -> dict[str, np.ndarray]:
        """infer(inputs) for a batch of `pairs` pairs: EngineTimeout past the watchdog, EngineFailed
        when an output has not one row per pair; infer's own exceptions pass through."""
        outputs = await self._watched(inputs, pairs)
        check_rows(outputs, pairs)
        return outputs

    def _new_executor(self) -> ThreadPoolExecutor:
        return ThreadPoolExecutor(max_workers=self.workers, thread_name_prefix="infer", initializer=name_os_thread)

    async def _watched(self, inputs: dict[str, np.ndarray], pairs: int) -> dict[str, np.ndarray]:
        call = asyncio.get_running_loop().run_in_executor(self._executor, self.infer, inputs)
        try:
            return await asyncio.wait_for(asyncio.shield(call), self.engine_timeout_s)
        except TimeoutError:
            pass
        self.watchdog_timeouts += 1
        self.abandoned_calls += 1
        call.add_done_callback(self._abandoned_call_returned)
        # The stuck thread holds its pool's slot: the next batches get a fresh pool.
        old, self._executor = self._executor, self._new_executor()
        if old is not None:
            old.shutdown(wait=False)
        raise EngineTimeout(
            f"the engine did not return within {self.engine_timeout_s:g} s for a batch of "
            f"{pairs} pairs (watchdog); the batch was abandoned, retry shortly"
        )

    def _abandoned_call_returned(self, call: asyncio.Future[dict[str, np.ndarray]]) -> None:
        self.abandoned_calls -= 1
        if not call.cancelled():
            call.exception()  # retrieved: nobody else waits for this result
        logger.warning("an engine call abandoned by the watchdog has returned; %d still running", self.abandoned_calls)


def check_rows(outputs: Mapping[str, np.ndarray], expected: int) -> None:
    wrong = {k: len(v) for k, v in outputs.items() if len(v) != expected}
    if wrong or not outputs:
        raise EngineFailed(f"the engine returned {wrong or 'no outputs'} rows for a batch of {expected} pairs")
