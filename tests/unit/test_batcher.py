"""The dynamic batcher with a fake infer: size, delay, ordering, errors, invariant, deadlines, cancellation."""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable

import numpy as np
import pytest

from service.errors import DeadlineExceeded, EngineFailed, NotReady, QueueFull
from service.serving.batcher import BatchStats, DynamicBatcher, EngineSlots
from tests.helpers import wait_until_async

WAIT_S = 30.0  # a wait on a condition returns once it holds: the deadline only bounds a failure


class FakeEngine:
    """Doubles its input; records every batch; optional delay and failure modes."""

    def __init__(self, delay_s: float = 0.0) -> None:
        self.delay_s = delay_s
        self.batches: list[list[float]] = []
        self.fail = False
        self.wrong_rows = False
        self.gate: threading.Event | None = None

    def __call__(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        if self.gate is not None:
            self.gate.wait(5)
        time.sleep(self.delay_s)  # simulates the engine's compute time
        x = inputs["x"]
        self.batches.append(x[:, 0].tolist())
        if self.fail:
            raise RuntimeError("boom")
        out = x * 2
        return {"y": out[:-1] if self.wrong_rows else out}


def req(*values: float) -> dict[str, np.ndarray]:
    return {"x": np.array([[v] for v in values], np.float32)}


async def make(engine: FakeEngine, **kw: float) -> DynamicBatcher:
    b = DynamicBatcher(engine, **kw)  # type: ignore[arg-type]
    await b.start()
    return b


def test_construction_limits_are_validated() -> None:
    e = FakeEngine()
    with pytest.raises(ValueError, match="max_batch_size"):
        DynamicBatcher(e, max_batch_size=0)
    with pytest.raises(ValueError, match="max_queue_pairs"):
        DynamicBatcher(e, max_batch_size=8, max_queue_pairs=4)
    with pytest.raises(ValueError, match="max_delay_ms"):
        DynamicBatcher(e, max_delay_ms=-1)


async def test_single_request_on_idle_engine_dispatches_at_once() -> None:
    e = FakeEngine()
    b = await make(e, max_batch_size=8, max_delay_ms=500)
    start = time.monotonic()
    res = await b.submit(req(1.0), 5)
    assert time.monotonic() - start < 0.25  # did not wait for max_delay
    assert res.outputs["y"].tolist() == [[2.0]]
    assert res.batch_size == 1
    await b.stop()


async def test_concurrent_requests_are_batched_up_to_max_size_in_order() -> None:
    e = FakeEngine(delay_s=0.05)
    b = await make(e, max_batch_size=4, max_delay_ms=20)
    results = await asyncio.gather(*(b.submit(req(float(i)), 5) for i in range(10)))
    assert [r.outputs["y"][0, 0] for r in results] == [2.0 * i for i in range(10)]
    assert max(len(x) for x in e.batches) == 4
    assert all(len(x) <= 4 for x in e.batches)
    assert sum(len(x) for x in e.batches) == 10
    flat = [v for batch in e.batches for v in batch]
    assert flat == sorted(flat)  # FIFO
    await b.stop()


async def test_a_requests_pairs_stay_together() -> None:
    e = FakeEngine(delay_s=0.02)
    b = await make(e, max_batch_size=4, max_delay_ms=20)
    results = await asyncio.gather(b.submit(req(1, 2, 3), 5), b.submit(req(4, 5), 5), b.submit(req(6), 5))
    assert results[0].outputs["y"][:, 0].tolist() == [2, 4, 6]
    assert results[1].outputs["y"][:, 0].tolist() == [8, 10]
    for batch in e.batches:  # never split: 1,2,3 together; 4,5 together
        assert (1 in batch) == (3 in batch)
        assert (4 in batch) == (5 in batch)
    await b.stop()


async def test_max_delay_bounds_the_wait_for_a_partial_batch() -> None:
    e = FakeEngine()
    gate = threading.Event()
    e.gate = gate
    b = await make(e, max_batch_size=8, max_delay_ms=100, workers=2)
    first = asyncio.ensure_future(b.submit(req(0), 5))  # occupies worker 1 (engine not idle)
    await wait_until_async(lambda: b.in_flight == 1, timeout=WAIT_S, what="the first request to be dispatched")
    start = time.monotonic()
    second = asyncio.ensure_future(b.submit(req(1), 5))
    third = asyncio.ensure_future(b.submit(req(2), 5))
    # Queued for max_delay, then taken by the second worker together: on a busy machine the poll may
    # first look after they were taken, so either state counts as having arrived.
    await wait_until_async(
        lambda: b.queued_pairs == 2 or b.in_flight == 2, timeout=WAIT_S, what="the second and third to arrive"
    )
    gate.set()
    await asyncio.gather(first, second, third)
    waited = time.monotonic() - start
    assert 0.08 <= waited < 3.0  # second and third waited about max_delay (not their 5 s deadline)
    assert [1.0, 2.0] in e.batches
    await b.stop()


async def test_full_batch_dispatches_without_waiting_for_the_delay() -> None:
    e = FakeEngine()
    gate = threading.Event()
    e.gate = gate
    b = await make(e, max_batch_size=2, max_delay_ms=2000, workers=2)
    blocker = asyncio.ensure_future(b.submit(req(9), 5))
    await wait_until_async(lambda: b.in_flight == 1, timeout=WAIT_S, what="the blocker to be dispatched")
    gate.set()
    start = time.monotonic()
    await asyncio.gather(b.submit(req(1), 5), b.submit(req(2), 5))
    assert time.monotonic() - start < 1.0
    await blocker
    await b.stop()


async def test_engine_error_fails_every_request_in_the_batch_and_the_loop_goes_on() -> None:
    e = FakeEngine(delay_s=0.02)
    b = await make(e, max_batch_size=8, max_delay_ms=10)
    e.fail = True
    results = await asyncio.gather(*(b.submit(req(i), 5) for i in range(3)), return_exceptions=True)
    assert all(isinstance(r, EngineFailed) for r in results)
    e.fail = False
    assert (await b.submit(req(4), 5)).outputs["y"][0, 0] == 8
    await b.stop()


async def test_output_count_invariant() -> None:
    e = FakeEngine()
    e.wrong_rows = True
    stats: list[BatchStats] = []
    b = await make(e, max_batch_size=8, max_delay_ms=10)
    b._on_batch = stats.append
    with pytest.raises(EngineFailed, match="rows"):
        await b.submit(req(1, 2), 5)
    assert stats
    assert not stats[-1].ok
    e.wrong_rows = False
    assert (await b.submit(req(3), 5)).outputs["y"].shape == (1, 1)
    await b.stop()


async def test_queue_bound_in_pairs() -> None:
    e = FakeEngine()
    e.gate = threading.Event()
    b = await make(e, max_batch_size=2, max_delay_ms=1, max_queue_pairs=4)
    running = asyncio.ensure_future(b.submit(req(0, 0), 5))  # dispatched, blocks the engine
    await wait_until_async(lambda: b.in_flight == 1, timeout=WAIT_S, what="the first request to be dispatched")
    queued = [asyncio.ensure_future(b.submit(req(1, 1), 5)), asyncio.ensure_future(b.submit(req(2, 2), 5))]
    await wait_until_async(lambda: b.queued_pairs == 4, timeout=WAIT_S, what="two 2-pair requests to be queued")
    with pytest.raises(QueueFull) as info:
        await b.submit(req(3), 5)
    assert info.value.retry_after_s >= 1
    e.gate.set()
    await asyncio.gather(running, *queued)
    await b.stop()


async def test_deadline_expired_in_queue_is_not_computed() -> None:
    e = FakeEngine()
    e.gate = threading.Event()
    b = await make(e, max_batch_size=1, max_delay_ms=1)
    running = asyncio.ensure_future(b.submit(req(0), 5))
    await wait_until_async(lambda: b.in_flight == 1, timeout=WAIT_S, what="the first request to be dispatched")
    start = time.monotonic()
    with pytest.raises(DeadlineExceeded):
        await b.submit(req(7), 0.1)
    assert time.monotonic() - start < 1.0  # answered at its deadline, not when the engine frees up
    e.gate.set()
    await running
    # Idle with nothing queued: had the expired request stayed in the queue, it would be computed by now.
    await wait_until_async(
        lambda: b.in_flight == 0 and b.queued_pairs == 0, timeout=WAIT_S, what="the batcher to be idle"
    )
    assert all(7.0 not in batch for batch in e.batches)
    assert b.expired == 1
    assert b.queued_pairs == 0
    await b.stop()


async def test_cancelled_request_leaves_the_queue_and_is_never_computed() -> None:
    e = FakeEngine()
    e.gate = threading.Event()
    b = await make(e, max_batch_size=1, max_delay_ms=1)
    running = asyncio.ensure_future(b.submit(req(0), 5))
    await wait_until_async(lambda: b.in_flight == 1, timeout=WAIT_S, what="the first request to be dispatched")
    doomed = asyncio.ensure_future(b.submit(req(5), 5))
    kept = asyncio.ensure_future(b.submit(req(6), 5))
    await wait_until_async(lambda: b.queued_pairs == 2, timeout=WAIT_S, what="two requests to be queued")
    doomed.cancel()  # what a client disconnect does
    await wait_until_async(lambda: b.cancelled == 1, timeout=WAIT_S, what="the cancelled request to leave the queue")
    assert b.queued_pairs == 1
    assert b.cancelled == 1
    e.gate.set()
    await asyncio.gather(running, kept)
    assert all(5.0 not in batch for batch in e.batches)
    await b.stop()


async def test_stop_drains_queued_work_then_refuses() -> None:
    e = FakeEngine(delay_s=0.05)
    b = await make(e, max_batch_size=1, max_delay_ms=1)
    jobs = [asyncio.ensure_future(b.submit(req(i), 5)) for i in range(3)]
    await wait_until_async(
        lambda: b.queued_requests + b.in_flight + len(e.batches) >= 3,
        timeout=WAIT_S,
        what="the three jobs to reach the batcher (queued, computing or computed)",
    )
    await b.stop(drain_s=5)
    assert [j.result().outputs["y"][0, 0] for j in jobs] == [0, 2, 4]
    with pytest.raises(NotReady):
        await b.submit(req(1), 5)


async def test_mismatched_input_rows_are_refused() -> None:
    b = await make(FakeEngine())
    with pytest.raises(ValueError, match="same non-zero number"):
        await b.submit({"x": np.zeros((2, 1)), "z": np.zeros((3, 1))}, 5)
    await b.stop()


async def test_reservations_count_against_the_queue_bound_until_released() -> None:
    e = FakeEngine()
    e.gate = threading.Event()
    b = await make(e, max_batch_size=2, max_delay_ms=1, max_queue_pairs=2)
    held = b.reserve(2)  # a request whose images are still being decoded
    assert b.reserved_pairs == 2
    with pytest.raises(QueueFull):
        b.reserve(1)
    with pytest.raises(QueueFull):
        await b.submit(req(1), 5)
    job = asyncio.ensure_future(b.submit(req(1, 2), 5, held))  # its room passes to the queued request
    await wait_until_async(
        lambda: b.queued_pairs == 2 or b.in_flight == 1, timeout=WAIT_S, what="the request to reach the batcher"
    )
    assert b.reserved_pairs == 0
    held.release()  # releasing twice is harmless
    assert b.reserved_pairs == 0
    e.gate.set()
    assert (await job).outputs["y"][:, 0].tolist() == [2, 4]
    await b.stop()


async def test_a_request_whose_deadline_passed_before_submit_is_refused() -> None:
    b = await make(FakeEngine())
    with pytest.raises(DeadlineExceeded):
        await b.submit(req(1), 0.0)
    assert b.queued_pairs == 0
    await b.stop()


async def test_watchdog_fails_a_hung_batch_and_the_next_batch_runs() -> None:
    e = FakeEngine()
    hang = threading.Event()
    e.gate = hang  # the first call hangs until released
    b = await make(e, max_batch_size=4, engine_timeout_s=0.2)
    with pytest.raises(EngineFailed, match="did not return within 0.2 s .*watchdog") as info:
        await b.submit(req(1.0), timeout_s=5)
    assert info.value.code == "engine_timeout"
    assert (b.watchdog_timeouts, b.abandoned_calls) == (1, 1)
    e.gate = None  # calls from now on return at once, in the fresh pool beside the stuck thread
    result = await b.submit(req(2.0), timeout_s=5)
    assert result.outputs["y"].tolist() == [[4.0]]
    assert b.abandoned_calls == 1  # the hung call still has not returned
    hang.set()
    await b.stop(1)


async def test_an_abandoned_call_that_returns_is_no_longer_counted() -> None:
    gate = threading.Event()
    e = FakeEngine()
    e.gate = gate
    b = await make(e, max_batch_size=4, engine_timeout_s=0.1)
    with pytest.raises(EngineFailed, match="watchdog"):
        await b.submit(req(1.0), timeout_s=5)
    assert b.abandoned_calls == 1
    gate.set()
    await wait_until_async(
        lambda: b.abandoned_calls == 0, timeout=WAIT_S, what="the released abandoned call to stop being counted"
    )
    await b.stop(1)


async def test_models_sharing_the_engine_take_turns_without_the_wait_counting_for_the_watchdog() -> None:
    """Batcher B waits for the slot A's long call holds: that wait is not B's engine time."""
    slots = EngineSlots(1)
    a_engine, b_engine = FakeEngine(delay_s=0.5), FakeEngine()
    a = DynamicBatcher(a_engine, max_batch_size=4, slots=slots)  # type: ignore[arg-type]
    b = DynamicBatcher(b_engine, max_batch_size=4, engine_timeout_s=0.3, slots=slots)  # type: ignore[arg-type]
    await a.start()
    await b.start()
    a_call = asyncio.ensure_future(a.submit(req(1.0), timeout_s=5))
    await wait_until_async(lambda: slots.busy == 1, timeout=WAIT_S, what="A's call to hold the only slot")
    answers = await asyncio.gather(*(b.submit(req(float(i)), timeout_s=5) for i in range(3)))
    assert [r.outputs["y"].tolist() for r in answers] == [[[0.0]], [[2.0]], [[4.0]]]
    assert sorted(x for batch in b_engine.batches for x in batch) == [0.0, 1.0, 2.0]
    assert b.watchdog_timeouts == 0
    await a_call
    assert slots.busy == 0
    await a.stop()
    await b.stop()


async def test_a_batcher_with_more_workers_widens_the_shared_slots() -> None:
    slots = EngineSlots(1)
    engine = FakeEngine(delay_s=0.2)
    b = DynamicBatcher(engine, max_batch_size=1, max_queue_pairs=4, workers=2, slots=slots)  # type: ignore[arg-type]
    await b.start()
    assert slots.slots == 2
    start = time.monotonic()
    await asyncio.gather(b.submit(req(1.0), timeout_s=5), b.submit(req(2.0), timeout_s=5))
    assert time.monotonic() - start < 0.35  # the two calls ran at once
    await b.stop()


async def test_a_hung_call_gives_its_shared_slot_back_when_the_watchdog_abandons_it() -> None:
    slots = EngineSlots(1)
    hang = threading.Event()
    e = FakeEngine()
    e.gate = hang
    b = DynamicBatcher(e, max_batch_size=4, engine_timeout_s=0.1, slots=slots)  # type: ignore[arg-type]
    await b.start()
    with pytest.raises(EngineFailed, match="watchdog"):
        await b.submit(req(1.0), timeout_s=5)
    assert slots.busy == 0
    hang.set()
    await wait_until_async(lambda: b.abandoned_calls == 0, timeout=WAIT_S, what="the hung call to return")
    assert slots.busy == 0  # given back once, not again when the thread returned
    await b.stop()


def test_watchdog_timeout_is_validated() -> None:
    with pytest.raises(ValueError, match="engine_timeout_s"):
        DynamicBatcher(FakeEngine(), engine_timeout_s=0)


async def test_refuse_if_full_refuses_before_any_body_is_read() -> None:
    b = DynamicBatcher(lambda x: x, max_batch_size=2, max_queue_pairs=2)
    await b.start()
    try:
        b.refuse_if_full()  # room: nothing is held afterwards
        assert b.reserved_pairs == 0
        held = b.reserve(2)
        with pytest.raises(QueueFull):
            b.refuse_if_full()
        held.release()
        b.refuse_if_full()
    finally:
        await b.stop()


# -- the realtime lane ----------------------------------------------------------------------------
async def _until(predicate: Callable[[], bool], what: str) -> None:
    await wait_until_async(predicate, timeout=WAIT_S, what=what)


async def test_a_realtime_request_goes_into_the_next_batch_ahead_of_queued_bulk_pairs() -> None:
    e = FakeEngine()
    e.gate = threading.Event()  # the engine holds the first batch until the queue is set up
    b = await make(e, max_batch_size=2, max_delay_ms=0, max_queue_pairs=16, bulk_pairs_under_realtime=2)
    first = asyncio.ensure_future(b.submit(req(0.0), 5))
    await _until(lambda: b.in_flight == 1, "the first request to be dispatched")
    bulk = [asyncio.ensure_future(b.submit(req(float(i), float(i)), 5)) for i in (1, 2, 3)]
    await _until(lambda: b.queued_pairs == 6, "three bulk requests to be queued")
    realtime = asyncio.ensure_future(b.submit(req(9.0), 5, priority="realtime"))
    await _until(lambda: b.queued_pairs == 7, "the realtime request to be queued")
    e.gate.set()
    await asyncio.gather(first, realtime, *bulk)
    # The realtime pair went into the batch after the one in progress; it took one bulk pair's room,
    # so the first bulk request (two pairs) was split.
    assert e.batches[1][0] == 9.0, e.batches
    assert all(len(x) <= 2 for x in e.batches)
    assert b.realtime_served == 1
    assert b.overtaken_pairs == 6
    assert [r.outputs["y"][:, 0].tolist() for r in [await f for f in bulk]] == [[2.0 * i] * 2 for i in (1, 2, 3)]
    await b.stop()


async def test_a_full_bulk_queue_never_refuses_a_realtime_request() -> None:
    b = await make(FakeEngine(), max_batch_size=4, max_queue_pairs=4, max_realtime_pairs=2)
    held = b.reserve(4)  # the bulk queue is full
    with pytest.raises(QueueFull, match="the queue holds 4 of 4 pairs"):
        b.reserve(1)
    b.refuse_if_full("realtime")  # no exception: its own lane
    res = await b.submit(req(5.0), 5, priority="realtime")
    assert res.outputs["y"].tolist() == [[10.0]]
    b.reserve(2, "realtime").release()
    with pytest.raises(QueueFull, match="the realtime lane holds"):
        b.reserve(3, "realtime")
    held.release()
    await b.stop()


async def test_while_a_control_loop_streams_a_bulk_request_is_computed_a_part_at_a_time() -> None:
    e = FakeEngine()
    b = await make(e, max_batch_size=8, max_delay_ms=0, bulk_pairs_under_realtime=1)
    await b.submit(req(0.5), 5, priority="realtime")  # a control loop is streaming
    res = await b.submit(req(1.0, 2.0, 3.0, 4.0), 5)
    assert res.outputs["y"][:, 0].tolist() == [2.0, 4.0, 6.0, 8.0]  # put together in row order
    assert e.batches[1:] == [[1.0], [2.0], [3.0], [4.0]]
    await b.stop()


async def test_a_split_request_whose_first_part_fails_fails_with_the_engines_error() -> None:
    e = FakeEngine()
    b = await make(e, max_batch_size=8, max_delay_ms=0, bulk_pairs_under_realtime=1)
    await b.submit(req(0.5), 5, priority="realtime")  # a control loop is streaming
    e.fail = True
    with pytest.raises(EngineFailed, match="inference failed"):
        await b.submit(req(1.0, 2.0, 3.0), 5)  # its rest is not computed, and it is not cancelled
    assert b.queued_pairs == 0
    await b.stop()


async def test_a_split_request_whose_caller_leaves_is_not_computed_further() -> None:
    e = FakeEngine()
    e.gate = threading.Event()
    b = await make(e, max_batch_size=8, max_delay_ms=0, bulk_pairs_under_realtime=1)
    await_rt = asyncio.ensure_future(b.submit(req(0.5), 5, priority="realtime"))
    e.gate.set()
    await await_rt
    e.gate.clear()
    job = asyncio.ensure_future(b.submit(req(1.0, 2.0, 3.0), 5))
    await _until(lambda: b.in_flight == 1 and b.queued_pairs == 2, "its first row to be computing")
    job.cancel()
    await _until(lambda: b.queued_pairs == 0, "its rest to leave the queue")
    e.gate.set()
    await _until(lambda: b.in_flight == 0, "the batcher to be idle")
    assert b.cancelled == 1
    assert e.batches[1:] == [[1.0]]
    await b.stop()
