"""Dynamic batching over an injected `infer(inputs) -> outputs` callable (Triton-like semantics).

Knows asyncio and numpy only: no HTTP, no ONNX Runtime.
- Requests enter a queue bounded in pairs; a request's pairs stay together in one batch, but for
  one case below: a bulk request may be split across batches while a control loop streams.
- A batch is dispatched when the queue holds max_batch_size pairs, when the oldest request has
  waited max_delay_ms, or at once when the engine is idle and that request is alone in the queue.
- Each request has a deadline: one that expires while queued is dropped before compute
  (DeadlineExceeded). A request whose caller goes away (cancellation) leaves the queue at once.
- The output-count invariant is checked: every output must have one row per input pair, else every
  request in the batch fails with EngineFailed; so does an exception from infer. The loop goes on.
- Two lanes: `realtime` (a control loop's frames) and `bulk` (everything else). Queued realtime
  pairs go into the next batch ahead of bulk pairs and dispatch it as soon as an engine worker is
  free; the realtime lane has its own bound (max_realtime_pairs), so a queue full of bulk pairs
  never refuses one. While a realtime request was queued within the last second, bulk pairs fill a
  batch only up to `bulk_pairs_under_realtime` pairs (its realtime pairs counted), taking a larger
  bulk request a part at a time (its answer is put together from the parts in order): the engine
  call a realtime frame waits for, and the one it rides in, stay short.
- infer runs in a thread pool (ONNX Runtime releases the GIL), `workers` batches at a time, each
  holding a slot of `EngineSlots`, which the batchers of several models share, first come first
  served; the slot is held from the engine call until the batch is answered.
- A watchdog: an infer call that has not returned engine_timeout_s after it started fails its batch
  with EngineTimeout (waiting for a slot does not count). Its thread cannot be stopped, so it is
  abandoned with its slot given back: later batches run in a fresh pool, and `abandoned_calls`
  (readiness reads it) counts those still running.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import deque
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from service.errors import DeadlineExceeded, EngineFailed, EngineTimeout, NotReady, QueueFull
from service.serving.threads import name_os_thread

logger = logging.getLogger(__name__)

Arrays = Mapping[str, np.ndarray]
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


LANES = ("realtime", "bulk")
REALTIME_ACTIVE_S = 1.0  # how long after a realtime request bulk batches stay small


@dataclass(eq=False)
class _Pending:
    inputs: Arrays
    pairs: int
    deadline: float  # time.monotonic()
    lane: _Lane
    enqueued: float = field(default_factory=time.monotonic)
    future: asyncio.Future[BatchResult] = field(default_factory=lambda: asyncio.get_running_loop().create_future())
    taken: int = 0  # rows handed to batches so far (all of them unless the request is split)
    parts: list[tuple[int, dict[str, np.ndarray]]] = field(default_factory=list)  # computed (start, outputs)

    @property
    def dispatched(self) -> bool:
        return self.taken > 0

    @property
    def remaining(self) -> int:
        """Rows still in the queue."""
        return self.pairs - self.taken


@dataclass(frozen=True)
class _Part:
    """Rows [start, stop) of a request, in one batch."""

    pending: _Pending
    start: int
    stop: int

    @property
    def pairs(self) -> int:
        return self.stop - self.start

    def inputs(self, name: str) -> np.ndarray:
        rows = np.asarray(self.pending.inputs[name])
        return rows if (self.start, self.stop) == (0, len(rows)) else rows[self.start : self.stop]


@dataclass(eq=False)
class _Lane:
    """One queue and its bound in pairs: queued, and reserved by requests still decoding."""

    name: str
    bound: int
    queue: deque[_Pending] = field(default_factory=deque)
    queued_pairs: int = 0
    reserved: int = 0

    def held(self) -> int:
        return self.queued_pairs + self.reserved


class Reservation:
    """Room for a request's pairs in the queue, taken when it arrives, before its images are decoded,
    so an overloaded service sheds load (503) before spending CPU on work it could not queue."""

    def __init__(self, lane: _Lane, pairs: int) -> None:
        self.lane, self.pairs, self._held = lane, pairs, True

    def release(self) -> None:
        if self._held:
            self._held = False
            self.lane.reserved -= self.pairs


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
        if workers < 1:
            raise ValueError("workers must be >= 1")
        if engine_timeout_s is not None and engine_timeout_s <= 0:
            raise ValueError("engine_timeout_s must be > 0 (or None: no watchdog)")
        self._infer = infer
        self.max_batch_size = max_batch_size
        self.max_delay_s = max_delay_ms / 1000.0
        self.max_queue_pairs = max_queue_pairs
        self.workers = workers
        self.engine_timeout_s = engine_timeout_s
        self._on_batch = on_batch
        self._slots = slots or EngineSlots(workers)
        # Realtime first: the order in which a batch takes its pairs.
        self._lanes = {
            "realtime": _Lane("realtime", max_realtime_pairs or 2 * max_batch_size),
            "bulk": _Lane("bulk", max_queue_pairs),
        }
        self.bulk_pairs_under_realtime = min(max_batch_size, bulk_pairs_under_realtime or max_batch_size)
        self._realtime_seen = -REALTIME_ACTIVE_S  # time.monotonic() of the last realtime request queued
        self._in_flight = 0
        self._batches = 0  # engine calls dispatched (the last batch's id)
        self._wakeup = asyncio.Event()
        self._executor: ThreadPoolExecutor | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._accepting = False
        self.cancelled = 0  # requests dropped because their caller went away
        self.expired = 0  # requests dropped because their deadline passed
        self.watchdog_timeouts = 0  # engine calls that passed engine_timeout_s
        self.abandoned_calls = 0  # of those, the ones still running
        self.realtime_served = 0  # realtime requests dispatched
        self.overtaken_pairs = 0  # bulk pairs queued before a realtime request and dispatched after it

    # -- life cycle -------------------------------------------------------------------------------
    async def start(self) -> None:
        self._executor = self._new_executor()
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
        for lane in self._lanes.values():
            while lane.queue:
                self._fail(lane.queue.popleft(), NotReady("the service is shutting down"))
            lane.queued_pairs = 0
        if self._executor is not None:
            self._executor.shutdown(wait=False, cancel_futures=True)

    @property
    def queued_pairs(self) -> int:
        return sum(lane.queued_pairs for lane in self._lanes.values())

    @property
    def queued_requests(self) -> int:
        return sum(len(lane.queue) for lane in self._lanes.values())

    @property
    def reserved_pairs(self) -> int:
        return sum(lane.reserved for lane in self._lanes.values())

    def lane_state(self) -> dict[str, dict[str, int]]:
        """Per lane: its bound, and the pairs and requests it holds now (for /stats)."""
        return {
            name: {"bound": lane.bound, "queued_pairs": lane.queued_pairs, "queued_requests": len(lane.queue)}
            for name, lane in self._lanes.items()
        }

    @property
    def in_flight(self) -> int:
        return self._in_flight

    @property
    def accepting(self) -> bool:
        return self._accepting

    # -- submitting -------------------------------------------------------------------------------
    def reserve(self, pairs: int, priority: str = "bulk") -> Reservation:
        """Admit a request of `pairs` pairs into the lane `priority` (LANES) or refuse it now
        (QueueFull, NotReady)."""
        if not self._accepting:
            raise NotReady("the service is not accepting work (starting up or shutting down)")
        lane = self._lanes[priority]
        if lane.held() + pairs > lane.bound:
            which = "queue" if priority == "bulk" else "realtime lane"
            raise QueueFull(
                f"the {which} holds {lane.held()} of {lane.bound} pairs; retry shortly",
                retry_after_s=max(1.0, self.max_delay_s * 4),
            )
        lane.reserved += pairs
        return Reservation(lane, pairs)

    def refuse_if_full(self, priority: str = "bulk") -> None:
        """QueueFull/NotReady now if not even one more pair could be queued: lets the caller refuse a
        request before reading and parsing its body, the costliest part of a refusal under overload."""
        self.reserve(1, priority).release()

    async def submit(
        self, inputs: Arrays, timeout_s: float, reservation: Reservation | None = None, priority: str = "bulk"
    ) -> BatchResult:
        """Queue one request (arrays with a leading pair axis) and wait for its rows of the outputs.

        With a reservation from reserve() the room (and the lane) is already held; without one it is
        taken here, in the lane `priority`."""
        pairs = _pair_count(inputs)
        if reservation is None:
            reservation = self.reserve(pairs, priority)
        reservation.release()  # the room passes to the queued request
        if not self._accepting:
            raise NotReady("the service is not accepting work (starting up or shutting down)")
        if timeout_s <= 0:
            self.expired += 1
            raise _expired(0.0)
        lane = reservation.lane
        pending = _Pending(inputs, pairs, time.monotonic() + timeout_s, lane)
        lane.queue.append(pending)
        lane.queued_pairs += pairs
        if lane.name == "realtime":
            self._realtime_seen = pending.enqueued
        self._wakeup.set()
        try:
            return await asyncio.wait_for(asyncio.shield(pending.future), timeout=max(0.0, timeout_s))
        except TimeoutError:
            if pending.dispatched:  # already computing: its answer is moments away
                return await pending.future
            if self._drop(pending, None):
                self.expired += 1
            raise _expired(timeout_s) from None
        except asyncio.CancelledError:
            if self._drop(pending, None):  # its rows not yet computed are not computed
                self.cancelled += 1
            raise

    def _drop(self, pending: _Pending, exc: Exception | None) -> bool:
        """Take a request out of the queue and fail its future with exc (None: cancel it).

        Returns False when it had already left the queue (dispatched or dropped before)."""
        try:
            pending.lane.queue.remove(pending)
        except ValueError:
            return False
        pending.lane.queued_pairs -= pending.remaining
        if exc is not None:
            self._fail(pending, exc)
        elif not pending.future.done():
            pending.future.cancel()
        return True

    # -- the loop ---------------------------------------------------------------------------------
    async def _worker(self, index: int) -> None:
        while True:
            await self._batch_due()
            # Taken before the slot is: taking it after, so that the pairs arriving while another
            # model computes would join it, left the server 80 MB larger after five hot swaps
            # under 16 clients (tests/e2e/test_model_repository.py), for a cause not found.
            batch = self._take()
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

    async def _engine_slot(self, batch: list[_Part]) -> None:
        """Wait for an engine slot (another model's batch may hold it); a batch whose worker is
        stopped meanwhile fails instead of leaving its requests waiting."""
        try:
            await self._slots.acquire()
        except asyncio.CancelledError:
            stopped = NotReady("the service is shutting down")
            for p in batch:
                self._drop(p.pending, stopped)  # the rest of a split request, if queued
                self._fail(p.pending, stopped)
            raise

    async def _batch_due(self) -> None:
        """Return when the queue's head should be dispatched."""
        while True:
            self._expire_queued()
            wait = self._dispatch_wait()
            if wait is not None and wait <= 0:
                return
            self._wakeup.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._wakeup.wait(), timeout=wait)

    def _dispatch_wait(self) -> float | None:
        """Seconds until the queue head should be dispatched; <= 0 now; None: queue is empty."""
        realtime, bulk = self._lanes["realtime"], self._lanes["bulk"]
        if realtime.queue:
            return 0.0  # a free worker asked: a control loop's frame never waits for company
        if not bulk.queue:
            return None
        if bulk.queued_pairs >= self._bulk_limit():
            return 0.0
        if self._in_flight == 0 and len(bulk.queue) == 1:
            return 0.0  # the engine is idle and the request is alone: waiting only adds latency
        return bulk.queue[0].enqueued + self.max_delay_s - time.monotonic()

    def _bulk_limit(self) -> int:
        """The bulk pairs a batch may take: fewer while a control loop is streaming."""
        active = time.monotonic() - self._realtime_seen < REALTIME_ACTIVE_S
        return self.bulk_pairs_under_realtime if active else self.max_batch_size

    def _expire_queued(self) -> None:
        now = time.monotonic()
        for lane in self._lanes.values():
            # A request split across batches is computing: the rest of it follows at once.
            for pending in [p for p in lane.queue if p.deadline <= now and not p.dispatched]:
                if self._drop(pending, _expired(pending.deadline - pending.enqueued)):
                    self.expired += 1

    def _take(self) -> list[_Part]:
        """The next batch: realtime pairs first, then bulk ones up to the bulk limit. A request's pairs
        stay together (the first request is taken whatever its size), but for a bulk request larger
        than a bulk limit below max_batch_size: a part of it is taken, the rest stays at the head."""
        batch: list[_Part] = []
        pairs = 0
        for lane in self._lanes.values():
            # Bulk pairs fill a batch only up to the bulk limit, counting the realtime pairs in it.
            limit = self.max_batch_size if lane.name == "realtime" else self._bulk_limit()
            split = limit < self.max_batch_size  # the bulk lane while a control loop streams
            while lane.queue:
                head = lane.queue[0]
                room = limit - pairs
                if split:
                    rows = min(head.remaining, room)  # a part of it, if that is all the room
                elif head.remaining <= room or not batch:
                    rows = head.remaining  # whole; the first request whatever its size
                else:
                    break
                if rows <= 0:
                    break
                batch.append(_Part(head, head.taken, head.taken + rows))
                head.taken += rows
                lane.queued_pairs -= rows
                if not head.remaining:
                    lane.queue.popleft()
                pairs += rows
        self._count_overtaking(batch)
        return batch

    def _count_overtaking(self, batch: list[_Part]) -> None:
        """For /stats: the bulk pairs still queued that arrived before a realtime request of this batch."""
        realtime = [p.pending for p in batch if p.pending.lane.name == "realtime"]
        if not realtime:
            return
        self.realtime_served += len(realtime)
        first = min(p.enqueued for p in realtime)
        self.overtaken_pairs += sum(p.remaining for p in self._lanes["bulk"].queue if p.enqueued < first)

    async def _run(self, batch: list[_Part]) -> None:
        """Compute a batch; its worker holds an engine slot meanwhile."""
        started = time.monotonic()
        self._batches += 1
        batch_id = self._batches
        queue_ms = tuple((started - p.pending.enqueued) * 1000 for p in batch)
        total = sum(p.pairs for p in batch)
        names = list(batch[0].pending.inputs)
        inputs = {n: np.concatenate([p.inputs(n) for p in batch]) for n in names}
        try:
            outputs = await self._call_engine(inputs, total)
            _check_rows(outputs, total)
        except Exception as exc:
            if isinstance(exc, EngineTimeout):
                logger.error("%s", exc.message)
            else:
                logger.exception("inference failed for a batch of %d pairs", total)
            err = exc if isinstance(exc, EngineFailed) else EngineFailed(f"inference failed: {type(exc).__name__}")
            for p in batch:
                self._drop(p.pending, err)  # the rest of a split request is not computed either
                self._fail(p.pending, err)
            self._report(BatchStats(total, len(batch), queue_ms, (time.monotonic() - started) * 1000, False))
            return
        inference_ms = (time.monotonic() - started) * 1000
        offset = 0
        for p, q_ms in zip(batch, queue_ms, strict=True):
            rows = {k: v[offset : offset + p.pairs] for k, v in outputs.items()}
            offset += p.pairs
            answer = _assembled(p, rows)
            if answer is not None and not p.pending.future.done():
                p.pending.future.set_result(BatchResult(answer, q_ms, inference_ms, total, batch_id, started))
        self._report(BatchStats(total, len(batch), queue_ms, inference_ms, True))

    def _new_executor(self) -> ThreadPoolExecutor:
        return ThreadPoolExecutor(max_workers=self.workers, thread_name_prefix="infer", initializer=name_os_thread)

    async def _call_engine(self, inputs: dict[str, np.ndarray], pairs: int) -> dict[str, np.ndarray]:
        call = asyncio.get_running_loop().run_in_executor(self._executor, self._infer, inputs)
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

    def _report(self, stats: BatchStats) -> None:
        if self._on_batch is not None:
            try:
                self._on_batch(stats)
            except Exception:
                logger.exception("on_batch observer failed")

    @staticmethod
    def _fail(pending: _Pending, exc: Exception) -> None:
        if not pending.future.done():
            pending.future.set_exception(exc)


def _assembled(part: _Part, rows: dict[str, np.ndarray]) -> dict[str, np.ndarray] | None:
    """A request's outputs once its last part is computed (its parts in row order), else None."""
    pending = part.pending
    if (part.start, part.stop) == (0, pending.pairs):
        return rows
    pending.parts.append((part.start, rows))
    if sum(len(next(iter(r.values()))) for _, r in pending.parts) < pending.pairs:
        return None
    parts = [r for _, r in sorted(pending.parts, key=lambda item: item[0])]
    return {k: np.concatenate([r[k] for r in parts]) for k in parts[0]}


def _expired(timeout_s: float) -> DeadlineExceeded:
    return DeadlineExceeded(
        f"the request's deadline of {timeout_s * 1000:.0f} ms passed while it was queued; it was not computed"
    )


def _pair_count(inputs: Arrays) -> int:
    counts = {len(v) for v in inputs.values()}
    if len(counts) != 1 or 0 in counts:
        raise ValueError(f"every input needs the same non-zero number of rows, got {sorted(counts)}")
    return counts.pop()


def _check_rows(outputs: Mapping[str, np.ndarray], expected: int) -> None:
    wrong = {k: len(v) for k, v in outputs.items() if len(v) != expected}
    if wrong or not outputs:
        raise EngineFailed(f"the engine returned {wrong or 'no outputs'} rows for a batch of {expected} pairs")
