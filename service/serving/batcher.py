"""Dynamic batching over an injected `infer(inputs) -> outputs` callable (Triton-like semantics).

Knows asyncio and numpy only: no HTTP, no ONNX Runtime. The loop that ties the queue state
(lanes.py: what a batch takes) to the engine calls (engine_runner.py); each request awaits its
rows of a batch's outputs here.
- A batch is dispatched when the queue holds max_batch_size pairs, when the oldest request has
  waited max_delay_ms, or at once when the engine is idle and that request is alone in the queue
  (an idle engine gains nothing by waiting), or when realtime pairs are queued and a worker is free.
- A request that expires while queued fails at its deadline, not when the engine frees up; one
  whose caller goes away leaves the queue at once, so its rows not yet computed are not computed.
- A failed engine call fails every request of its batch (EngineFailed) and the loop goes on: one
  bad batch does not take the model down.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from service.errors import DeadlineExceeded, EngineFailed, EngineTimeout, NotReady
from service.serving.engine_runner import EngineRunner, EngineSlots, InferFn
from service.serving.lanes import BULK, LANES, Arrays, Lanes, Part, Pending, Reservation, batch_inputs, pair_count
from service.serving.lanes import answers as batch_answers

__all__ = ["LANES", "Arrays", "BatchResult", "BatchStats", "DynamicBatcher", "EngineSlots", "InferFn", "Reservation"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class BatchStats:
    """What one dispatched batch reports to observers (metrics)."""

    batch_size: int  # pairs
    requests: int
    queue_ms: tuple[float, ...]  # per request
    inference_ms: float
    ok: bool


@dataclass(frozen=True)
class BatchResult:
    outputs: dict[str, np.ndarray]  # this request's rows only
    queue_ms: float
    inference_ms: float
    batch_size: int
    batch_id: int = 0  # the engine call's sequence number: requests of one batch share it
    engine_started: float = 0.0  # time.monotonic() when that call began


class DynamicBatcher:
    def __init__(
        self,
        infer: InferFn,
        *,
        max_batch_size: int = 8,
        max_delay_ms: float = 5.0,
        max_queue_pairs: int = 64,
        workers: int = 1,
        engine_timeout_s: float | None = None,
        max_realtime_pairs: int | None = None,
        bulk_pairs_under_realtime: int | None = None,
        on_batch: Callable[[BatchStats], None] | None = None,
        slots: EngineSlots | None = None,
    ) -> None:
        if max_batch_size < 1:
            raise ValueError("max_batch_size must be >= 1")
        if max_delay_ms < 0:
            raise ValueError("max_delay_ms must be >= 0")
        if max_queue_pairs < max_batch_size:
            raise ValueError("max_queue_pairs must be >= max_batch_size")
        self._runner = EngineRunner(infer, workers=workers, engine_timeout_s=engine_timeout_s)
        self.max_batch_size = max_batch_size
        self.max_delay_s = max_delay_ms / 1000.0
        self.max_queue_pairs = max_queue_pairs
        self.workers = workers
        self.engine_timeout_s = engine_timeout_s
        self._on_batch = on_batch
        self._slots = slots or EngineSlots(workers)
        self._lanes = Lanes(
            max_batch_size,
            bulk_bound=max_queue_pairs,
            realtime_bound=max_realtime_pairs or 2 * max_batch_size,
            bulk_pairs_under_realtime=bulk_pairs_under_realtime,
            retry_after_s=max(1.0, self.max_delay_s * 4),
        )
        self.bulk_pairs_under_realtime = self._lanes.bulk_pairs_under_realtime
        self._futures: dict[Pending, asyncio.Future[BatchResult]] = {}  # by queued request
        self._in_flight = 0
        self._batches = 0  # engine calls dispatched (the last batch's id)
        self._wakeup = asyncio.Event()
        self._tasks: list[asyncio.Task[None]] = []
        self._accepting = False
        self.cancelled = 0  # requests dropped because their caller went away
        self.expired = 0  # requests dropped because their deadline passed

    # -- life cycle -------------------------------------------------------------------------------
    async def start(self) -> None:
        self._runner.start()
        self._slots.widen(self.workers)  # on the event loop: the slots' semaphore belongs to it
        self._accepting = True
        self._tasks = [asyncio.create_task(self._worker(i), name=f"batcher-{i}") for i in range(self.workers)]

    async def stop(self, drain_s: float = 10.0) -> None:
        """Refuse new work, let queued and in-flight work finish within drain_s, then stop."""
        self._accepting = False
        end = time.monotonic() + drain_s
        while (self.queued_requests or self._in_flight) and time.monotonic() < end:
            await asyncio.sleep(0.01)
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        for pending in self._lanes.clear():
            self._fail(pending, NotReady("the service is shutting down"))
        self._runner.shutdown()

    # -- what observers read ----------------------------------------------------------------------
    @property
    def _infer(self) -> InferFn:
        return self._runner.infer

    @_infer.setter
    def _infer(self, infer: InferFn) -> None:  # the integration tests slow the engine down this way
        self._runner.infer = infer

    @property
    def queued_pairs(self) -> int:
        return self._lanes.queued_pairs

    @property
    def queued_requests(self) -> int:
        return self._lanes.queued_requests

    @property
    def reserved_pairs(self) -> int:
        return self._lanes.reserved_pairs

    def lane_state(self) -> dict[str, dict[str, int]]:
        """Per lane: its bound, and the pairs and requests it holds now (for /stats)."""
        return self._lanes.state()

    @property
    def realtime_served(self) -> int:
        return self._lanes.realtime_served

    @property
    def overtaken_pairs(self) -> int:
        return self._lanes.overtaken_pairs

    @property
    def watchdog_timeouts(self) -> int:
        return self._runner.watchdog_timeouts

    @property
    def abandoned_calls(self) -> int:
        return self._runner.abandoned_calls

    @property
    def in_flight(self) -> int:
        return self._in_flight

    @property
    def accepting(self) -> bool:
        return self._accepting

    # -- submitting -------------------------------------------------------------------------------
    def reserve(self, pairs: int, priority: str = BULK) -> Reservation:
        """Admit a request of `pairs` pairs into the lane `priority` (LANES) or refuse it now
        (QueueFull, NotReady)."""
        if not self._accepting:
            raise NotReady("the service is not accepting work (starting up or shutting down)")
        return self._lanes.reserve(pairs, priority)

    def refuse_if_full(self, priority: str = BULK) -> None:
        """QueueFull/NotReady now if not even one more pair could be queued: lets the caller refuse a
        request before reading and parsing its body, the costliest part of a refusal under overload."""
        self.reserve(1, priority).release()

    async def submit(
        self, inputs: Arrays, timeout_s: float, reservation: Reservation | None = None, priority: str = BULK
    ) -> BatchResult:
        """Queue one request (arrays with a leading pair axis) and wait for its rows of the outputs.

        With a reservation from reserve() the room (and the lane) is already held; without one it is
        taken here, in the lane `priority`."""
        pairs = pair_count(inputs)
        if reservation is None:
            reservation = self.reserve(pairs, priority)
        reservation.release()  # the room passes to the queued request
        if not self._accepting:
            raise NotReady("the service is not accepting work (starting up or shutting down)")
        if timeout_s <= 0:
            self.expired += 1
            raise _expired(0.0)
        now = time.monotonic()
        pending = self._lanes.enqueue(reservation.lane, inputs, pairs, now + timeout_s, now)
        future: asyncio.Future[BatchResult] = asyncio.get_running_loop().create_future()
        self._futures[pending] = future
        self._wakeup.set()
        try:
            return await asyncio.wait_for(asyncio.shield(future), timeout=max(0.0, timeout_s))
        except TimeoutError:
            if pending.dispatched:  # already computing: its answer is moments away
                return await future
            if self._drop(pending, None):
                self.expired += 1
            raise _expired(timeout_s) from None
        except asyncio.CancelledError:
            if self._drop(pending, None):  # its rows not yet computed are not computed
                self.cancelled += 1
            raise
        finally:
            self._futures.pop(pending, None)

    def _drop(self, pending: Pending, exc: Exception | None) -> bool:
        """Take a request out of the queue and fail its future with exc (None: cancel it).

        Returns False when it had already left the queue (dispatched or dropped before)."""
        if not self._lanes.drop(pending):
            return False
        if exc is not None:
            self._fail(pending, exc)
        elif (future := self._futures.get(pending)) is not None and not future.done():
            future.cancel()
        return True

    def _fail(self, pending: Pending, exc: Exception) -> None:
        future = self._futures.get(pending)
        if future is not None and not future.done():
            future.set_exception(exc)

    def _fail_batch(self, batch: list[Part], exc: Exception) -> None:
        for p in batch:
            self._drop(p.pending, exc)  # the rest of a split request, if queued, is not computed either
            self._fail(p.pending, exc)

    # -- the loop ---------------------------------------------------------------------------------
    async def _worker(self, index: int) -> None:
        while True:
            await self._batch_due()
            # Taken before the slot is: taking it after, so that the pairs arriving while another
            # model computes would join it, left the server larger after hot swaps under load
            # (tests/e2e/test_model_repository.py), for a cause not found.
            batch = self._lanes.take(time.monotonic())
            self._in_flight += 1
            try:
                await self._engine_slot(batch)
                try:
                    await self._run(batch)
                finally:
                    self._slots.release()  # a call the watchdog abandoned gives it back too
            except Exception:  # never let one batch kill the loop
                logger.exception("batcher worker %d: unexpected error", index)
            finally:
                self._in_flight -= 1
                self._wakeup.set()

    async def _engine_slot(self, batch: list[Part]) -> None:
        """Wait for an engine slot (another model's batch may hold it); a batch whose worker is
        stopped meanwhile fails instead of leaving its requests waiting."""
        try:
            await self._slots.acquire()
        except asyncio.CancelledError:
            self._fail_batch(batch, NotReady("the service is shutting down"))
            raise

    async def _batch_due(self) -> None:
        """Return when the queue's head should be dispatched."""
        while True:
            self._expire_queued()
            now = time.monotonic()
            wait = self._lanes.dispatch_wait(now, engine_idle=self._in_flight == 0, max_delay_s=self.max_delay_s)
            if wait is not None and wait <= 0:
                return
            self._wakeup.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._wakeup.wait(), timeout=wait)

    def _expire_queued(self) -> None:
        for pending in self._lanes.expire(time.monotonic()):
            self._fail(pending, _expired(pending.deadline - pending.enqueued))
            self.expired += 1

    async def _run(self, batch: list[Part]) -> None:
        """Compute a batch; its worker holds an engine slot meanwhile."""
        started = time.monotonic()
        self._batches += 1
        batch_id = self._batches
        queue_ms = tuple((started - p.pending.enqueued) * 1000 for p in batch)
        total = sum(p.pairs for p in batch)
        try:
            outputs = await self._runner.call(batch_inputs(batch), total)
        except Exception as exc:
            if isinstance(exc, EngineTimeout):
                logger.error("%s", exc.message)
            else:
                logger.exception("inference failed for a batch of %d pairs", total)
            err = exc if isinstance(exc, EngineFailed) else EngineFailed(f"inference failed: {type(exc).__name__}")
            self._fail_batch(batch, err)
            self._report(BatchStats(total, len(batch), queue_ms, (time.monotonic() - started) * 1000, False))
            return
        inference_ms = (time.monotonic() - started) * 1000
        for p, answer in batch_answers(batch, outputs):
            future = self._futures.get(p.pending)
            if future is not None and not future.done():
                q_ms = (started - p.pending.enqueued) * 1000
                future.set_result(BatchResult(answer, q_ms, inference_ms, total, batch_id, started))
        self._report(BatchStats(total, len(batch), queue_ms, inference_ms, True))

    def _report(self, stats: BatchStats) -> None:
        if self._on_batch is not None:
            try:
                self._on_batch(stats)
            except Exception:
                logger.exception("on_batch observer failed")


def _expired(timeout_s: float) -> DeadlineExceeded:
    return DeadlineExceeded(
        f"the request's deadline of {timeout_s * 1000:.0f} ms passed while it was queued; it was not computed"
    )
