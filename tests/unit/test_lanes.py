"""The batcher's queue state alone, synchronously, with the time passed in: no event loop, no engine."""

from __future__ import annotations

import numpy as np
import pytest

from service.errors import QueueFull
from service.serving.lanes import (
    BULK,
    LANES,
    REALTIME,
    REALTIME_ACTIVE_S,
    Lanes,
    Part,
    Pending,
    answers,
    batch_inputs,
    pair_count,
)

T0 = 100.0  # time.monotonic() at the start of each test


def rows(*values: float) -> dict[str, np.ndarray]:
    return {"x": np.array([[v] for v in values], np.float32)}


def make(max_batch_size: int = 4, bulk_under_realtime: int | None = None, **kw: int) -> Lanes:
    bounds = {"bulk_bound": 16, "realtime_bound": 8, **kw}
    return Lanes(max_batch_size, bulk_pairs_under_realtime=bulk_under_realtime, retry_after_s=2.0, **bounds)


def queue(lanes: Lanes, lane: str, *values: float, now: float = T0, timeout_s: float = 5.0) -> Pending:
    inputs = rows(*values)
    return lanes.enqueue(lanes.lanes[lane], inputs, pair_count(inputs), now + timeout_s, now)


def taken(batch: list[Part]) -> list[list[float]]:
    """Each part's input values, in batch order."""
    return [p.inputs("x")[:, 0].tolist() for p in batch]


def doubled(batch: list[Part]) -> dict[str, np.ndarray]:
    """What an engine that doubles its input answers for the batch."""
    return {"y": batch_inputs(batch)["x"] * 2}


def test_the_lane_names_are_defined_once_realtime_first() -> None:
    assert (REALTIME, BULK) == ("realtime", "bulk")
    assert LANES == (REALTIME, BULK)
    assert list(make().lanes) == list(LANES)


def test_realtime_pairs_go_first_and_the_bulk_pairs_they_overtake_are_counted() -> None:
    lanes = make(max_batch_size=4)
    queue(lanes, BULK, 1, 1, now=T0)
    queue(lanes, BULK, 2, 2, now=T0 + 0.01)
    queue(lanes, REALTIME, 9, now=T0 + 0.02)
    assert lanes.dispatch_wait(T0 + 0.02, engine_idle=False, max_delay_s=1.0) == 0.0
    first = lanes.take(T0 + 0.03)
    # The frame leads; bulk requests follow whole while they fit (no smaller bulk limit was set).
    assert taken(first) == [[9.0], [1.0, 1.0]]
    assert lanes.realtime_served == 1
    assert lanes.overtaken_pairs == 2  # the bulk pairs left queued that arrived before the frame
    assert taken(lanes.take(T0 + 0.04)) == [[2.0, 2.0]]
    assert lanes.realtime_served == 1
    assert lanes.queued_pairs == 0
    assert lanes.queued_requests == 0


def test_a_requests_pairs_stay_together_while_no_control_loop_streams() -> None:
    lanes = make(max_batch_size=4, bulk_under_realtime=1)
    queue(lanes, BULK, 1, 1, 1)
    queue(lanes, BULK, 2, 2)
    queue(lanes, BULK, 3)
    assert lanes.bulk_limit(T0) == 4  # no realtime request yet: the smaller limit does not apply
    assert taken(lanes.take(T0)) == [[1.0, 1.0, 1.0]]  # the next request does not fit: it waits whole
    assert taken(lanes.take(T0)) == [[2.0, 2.0], [3.0]]  # FIFO: the one behind it does not jump ahead


def test_the_first_request_is_taken_whole_whatever_its_size() -> None:
    lanes = make(max_batch_size=2)
    queue(lanes, BULK, 1, 2, 3, 4, 5)
    assert taken(lanes.take(T0)) == [[1.0, 2.0, 3.0, 4.0, 5.0]]


def test_a_bulk_request_is_split_only_while_realtime_traffic_is_recent() -> None:
    lanes = make(max_batch_size=4, bulk_under_realtime=1)
    queue(lanes, REALTIME, 0.5, now=T0)
    assert taken(lanes.take(T0)) == [[0.5]]
    assert lanes.bulk_limit(T0 + 0.5) == 1
    big = queue(lanes, BULK, 1, 2, 3, now=T0 + 0.5)
    first = lanes.take(T0 + 0.5)
    assert taken(first) == [[1.0]]
    assert (big.taken, big.remaining, lanes.queued_pairs) == (1, 2, 2)
    assert lanes.bulk.queue[0] is big  # the rest stays at the head
    # The control loop stopped: the rest goes in one batch.
    later = T0 + REALTIME_ACTIVE_S + 0.01
    assert lanes.bulk_limit(later) == 4
    second = lanes.take(later)
    assert taken(second) == [[2.0, 3.0]]
    assert lanes.queued_requests == 0
    # Computed out of order, the parts are put back together in row order, once the last is in.
    assert list(answers(second, doubled(second))) == []
    [(part, answer)] = list(answers(first, doubled(first)))
    assert part.pending is big
    assert answer["y"][:, 0].tolist() == [2.0, 4.0, 6.0]


def test_each_request_of_a_batch_gets_its_own_rows() -> None:
    lanes = make(max_batch_size=8)
    a = queue(lanes, BULK, 1, 2)
    b = queue(lanes, BULK, 3)
    batch = lanes.take(T0)
    assert batch_inputs(batch)["x"][:, 0].tolist() == [1.0, 2.0, 3.0]
    got = {id(p.pending): answer["y"][:, 0].tolist() for p, answer in answers(batch, doubled(batch))}
    assert got == {id(a): [2.0, 4.0], id(b): [6.0]}


def test_the_pair_bound_refuses_and_the_realtime_lane_has_its_own() -> None:
    lanes = make(max_batch_size=4, bulk_bound=4, realtime_bound=2)
    queue(lanes, BULK, 1, 1, 1)
    with pytest.raises(QueueFull, match="the queue holds 3 of 4 pairs") as info:
        lanes.reserve(2, BULK)
    assert info.value.retry_after_s == 2.0
    lanes.reserve(1, BULK)  # exactly full
    with pytest.raises(QueueFull):
        lanes.reserve(1, BULK)
    lanes.reserve(2, REALTIME).release()  # a full bulk queue never refuses a frame
    with pytest.raises(QueueFull, match="the realtime lane holds 0 of 2 pairs"):
        lanes.reserve(3, REALTIME)


def test_reservations_count_until_released_once() -> None:
    lanes = make(bulk_bound=4)
    held = lanes.reserve(3, BULK)
    assert lanes.reserved_pairs == 3
    assert lanes.bulk.held() == 3
    with pytest.raises(QueueFull, match="holds 3 of 4"):
        lanes.reserve(2, BULK)
    held.release()
    held.release()  # harmless
    assert lanes.reserved_pairs == 0
    lanes.reserve(4, BULK)
    assert lanes.state()[BULK] == {"bound": 4, "queued_pairs": 0, "queued_requests": 0}


def test_an_expired_request_is_dropped_before_compute() -> None:
    lanes = make(max_batch_size=4)
    doomed = queue(lanes, BULK, 7, timeout_s=0.1)
    kept = queue(lanes, BULK, 8, 8, timeout_s=5.0)
    assert lanes.expire(T0 + 0.05) == []
    assert lanes.expire(T0 + 0.1) == [doomed]
    assert lanes.queued_pairs == 2
    assert lanes.expire(T0 + 0.2) == []  # dropped once
    assert taken(lanes.take(T0 + 0.2)) == [[8.0, 8.0]]
    assert kept.remaining == 0


def test_a_split_request_already_computing_does_not_expire() -> None:
    lanes = make(max_batch_size=4, bulk_under_realtime=1)
    queue(lanes, REALTIME, 0.5)
    lanes.take(T0)
    split = queue(lanes, BULK, 1, 2, timeout_s=0.1)
    lanes.take(T0)  # its first row is computing
    assert lanes.expire(T0 + 1.0) == []
    assert lanes.bulk.queue[0] is split


def test_drop_and_clear_give_back_the_queued_pairs() -> None:
    lanes = make()
    a = queue(lanes, BULK, 1, 1)
    queue(lanes, REALTIME, 2)
    assert lanes.drop(a)
    assert not lanes.drop(a)  # already gone
    assert lanes.queued_pairs == 1
    assert [p.inputs["x"][0, 0] for p in lanes.clear()] == [2.0]
    assert (lanes.queued_pairs, lanes.queued_requests) == (0, 0)


def test_dispatch_wait() -> None:
    lanes = make(max_batch_size=2)
    assert lanes.dispatch_wait(T0, engine_idle=True, max_delay_s=0.05) is None
    queue(lanes, BULK, 1, now=T0)
    assert lanes.dispatch_wait(T0, engine_idle=True, max_delay_s=0.05) == 0.0  # alone, engine idle
    assert lanes.dispatch_wait(T0 + 0.01, engine_idle=False, max_delay_s=0.05) == pytest.approx(0.04)
    queue(lanes, BULK, 2, now=T0 + 0.01)
    assert lanes.dispatch_wait(T0 + 0.01, engine_idle=False, max_delay_s=0.05) == 0.0  # a full batch


def test_pair_count_needs_equal_non_zero_rows() -> None:
    assert pair_count(rows(1, 2, 3)) == 3
    with pytest.raises(ValueError, match="same non-zero number"):
        pair_count({"x": np.zeros((2, 1)), "z": np.zeros((3, 1))})
    with pytest.raises(ValueError, match="same non-zero number"):
        pair_count({"x": np.zeros((0, 1))})
