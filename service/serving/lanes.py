"""The batcher's queue state: two lanes, the room reserved in them, and which pairs the next batch takes.

Kept synchronous (no awaits, no threads, the time passed in) so that every decision about what
goes into a batch can be tested without an event loop or an engine; the batcher's loop only asks.
- A request's pairs stay together in one batch, so that one engine call answers it and a batch is
  never a request's fragments, but for one case: while a control loop streams, a bulk request may
  be split across batches, and its rows are put back together here, in order, from the parts.
- Two lanes: `realtime` (a control loop's frames) and `bulk` (everything else). Realtime pairs go
  into the next batch ahead of bulk pairs, and the realtime lane has its own bound, so a queue full
  of bulk pairs never refuses a frame. While a realtime request was queued within the last
  REALTIME_ACTIVE_S, bulk pairs fill a batch only up to `bulk_pairs_under_realtime` pairs (its
  realtime pairs counted): the engine call a frame waits for, and the one it rides in, stay short.
- Room is reserved when a request arrives, before its images are decoded, so an overloaded
  service sheds load before spending CPU on work it could not queue.
- A request whose deadline passes while queued is dropped before compute: nobody awaits its answer.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal, get_args

import numpy as np

from service.errors import QueueFull

LaneName = Literal["realtime", "bulk"]  # the lanes' names, for the schemas that take one
REALTIME: LaneName = "realtime"
BULK: LaneName = "bulk"
LANES: tuple[LaneName, ...] = get_args(LaneName)  # in the order a batch takes its pairs
REALTIME_ACTIVE_S = 1.0  # how long after a realtime request bulk batches stay small

Arrays = Mapping[str, np.ndarray]


@dataclass(eq=False)
class Lane:
    """One queue and its bound in pairs: queued, and reserved by requests still decoding."""

    name: str
    bound: int
    queue: deque[Pending] = field(default_factory=deque)
    queued_pairs: int = 0
    reserved: int = 0

    def held(self) -> int:
        return self.queued_pairs + self.reserved


@dataclass(eq=False)
class Pending:
    """A queued request. Compared by identity: two requests with equal inputs are still two."""

    inputs: Arrays
    pairs: int
    deadline: float  # time.monotonic()
    lane: Lane
    enqueued: float  # time.monotonic()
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
class Part:
    """Rows [start, stop) of a request, in one batch."""

    pending: Pending
    start: int
    stop: int

    @property
    def pairs(self) -> int:
        return self.stop - self.start

    @property
    def whole(self) -> bool:
        return (self.start, self.stop) == (0, self.pending.pairs)

    def inputs(self, name: str) -> np.ndarray:
        rows = np.asarray(self.pending.inputs[name])
        return rows if (self.start, self.stop) == (0, len(rows)) else rows[self.start : self.stop]

    def assembled(self, rows: dict[str, np.ndarray]) -> dict[str, np.ndarray] | None:
        """The request's outputs once its last part is computed (its parts in row order), else None."""
        pending = self.pending
        if self.whole:
            return rows
        pending.parts.append((self.start, rows))
        if sum(len(next(iter(r.values()))) for _, r in pending.parts) < pending.pairs:
            return None
        return joined([r for _, r in sorted(pending.parts, key=lambda item: item[0])])


class Reservation:
    """Room for a request's pairs in a lane, held until the request is queued (or gives up)."""

    def __init__(self, lane: Lane, pairs: int) -> None:
        self.lane, self.pairs, self._held = lane, pairs, True

    def release(self) -> None:
        if self._held:
            self._held = False
            self.lane.reserved -= self.pairs


def joined(parts: Sequence[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Arrays of consecutive row ranges, one mapping a range, joined per name in the order given:
    the one way a request's rows are put back together, across batches or across submissions."""
    if len(parts) == 1:
        return dict(parts[0])
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def pair_count(inputs: Arrays) -> int:
    counts = {len(v) for v in inputs.values()}
    if len(counts) != 1 or 0 in counts:
        raise ValueError(f"every input needs the same non-zero number of rows, got {sorted(counts)}")
    return counts.pop()


def batch_inputs(batch: list[Part]) -> dict[str, np.ndarray]:
    """The engine's inputs for a batch: its parts' rows, in batch order."""
    return joined([{n: p.inputs(n) for n in p.pending.inputs} for p in batch])


def answers(batch: list[Part], outputs: Mapping[str, np.ndarray]) -> Iterator[tuple[Part, dict[str, np.ndarray]]]:
    """Each request of a batch whose answer is complete, with that answer (a split request's rows
    only once its last part is computed)."""
    offset = 0
    for part in batch:
        rows = {k: v[offset : offset + part.pairs] for k, v in outputs.items()}
        offset += part.pairs
        answer = part.assembled(rows)
        if answer is not None:
            yield part, answer


class Lanes:
    """Both lanes, realtime first, and the choice of each batch's pairs."""

    def __init__(
        self,
        max_batch_size: int,
        *,
        bulk_bound: int,
        realtime_bound: int,
        bulk_pairs_under_realtime: int | None = None,
        retry_after_s: float = 1.0,
    ) -> None:
        self.max_batch_size = max_batch_size
        self.lanes: dict[str, Lane] = {REALTIME: Lane(REALTIME, realtime_bound), BULK: Lane(BULK, bulk_bound)}
        self.bulk_pairs_under_realtime = min(max_batch_size, bulk_pairs_under_realtime or max_batch_size)
        self.retry_after_s = retry_after_s
        self.realtime_seen = -REALTIME_ACTIVE_S  # time.monotonic() of the last realtime request queued
        self.realtime_served = 0  # realtime requests dispatched
        self.overtaken_pairs = 0  # bulk pairs queued before a realtime request and dispatched after it

    @property
    def realtime(self) -> Lane:
        return self.lanes[REALTIME]

    @property
    def bulk(self) -> Lane:
        return self.lanes[BULK]

    @property
    def queued_pairs(self) -> int:
        return sum(lane.queued_pairs for lane in self.lanes.values())

    @property
    def queued_requests(self) -> int:
        return sum(len(lane.queue) for lane in self.lanes.values())

    @property
    def reserved_pairs(self) -> int:
        return sum(lane.reserved for lane in self.lanes.values())

    def state(self) -> dict[str, dict[str, int]]:
        """Per lane: its bound, and the pairs and requests it holds now."""
        return {
            name: {"bound": lane.bound, "queued_pairs": lane.queued_pairs, "queued_requests": len(lane.queue)}
            for name, lane in self.lanes.items()
        }

    # -- entering and leaving ---------------------------------------------------------------------
    def reserve(self, pairs: int, lane_name: str = BULK) -> Reservation:
        """Room for `pairs` pairs in the lane `lane_name` (LANES), or QueueFull."""
        lane = self.lanes[lane_name]
        if lane.held() + pairs > lane.bound:
            which = "queue" if lane_name == BULK else "realtime lane"
            raise QueueFull(
                f"the {which} holds {lane.held()} of {lane.bound} pairs; retry shortly",
                retry_after_s=self.retry_after_s,
            )
        lane.reserved += pairs
        return Reservation(lane, pairs)

    def enqueue(self, lane: Lane, inputs: Arrays, pairs: int, deadline: float, now: float) -> Pending:
        pending = Pending(inputs, pairs, deadline, lane, enqueued=now)
        lane.queue.append(pending)
        lane.queued_pairs += pairs
        if lane.name == REALTIME:
            self.realtime_seen = now
        return pending

    @staticmethod
    def drop(pending: Pending) -> bool:
        """Take a request's queued rows out of its lane; False when none were left there."""
        try:
            pending.lane.queue.remove(pending)
        except ValueError:
            return False
        pending.lane.queued_pairs -= pending.remaining
        return True

    def expire(self, now: float) -> list[Pending]:
        """Drop the queued requests whose deadline has passed, and return them."""
        expired: list[Pending] = []
        for lane in self.lanes.values():
            # A request split across batches is computing: the rest of it follows at once.
            for pending in [p for p in lane.queue if p.deadline <= now and not p.dispatched]:
                if self.drop(pending):
                    expired.append(pending)
        return expired

    def clear(self) -> list[Pending]:
        """Empty both lanes (the batcher is stopping), returning what they held."""
        left: list[Pending] = []
        for lane in self.lanes.values():
            left.extend(lane.queue)
            lane.queue.clear()
            lane.queued_pairs = 0
        return left

    # -- the next batch ---------------------------------------------------------------------------
    def bulk_limit(self, now: float) -> int:
        """The bulk pairs a batch may take: fewer while a control loop is streaming."""
        active = now - self.realtime_seen < REALTIME_ACTIVE_S
        return self.bulk_pairs_under_realtime if active else self.max_batch_size

    def dispatch_wait(self, now: float, *, engine_idle: bool, max_delay_s: float) -> float | None:
        """Seconds until the next batch is due; <= 0: now; None: both lanes are empty."""
        if self.realtime.queue:
            return 0.0  # a free worker asked: a control loop's frame never waits for company
        bulk = self.bulk
        if not bulk.queue:
            return None
        if bulk.queued_pairs >= self.bulk_limit(now):
            return 0.0
        if engine_idle and len(bulk.queue) == 1:
            return 0.0  # the engine is idle and the request is alone: waiting only adds latency
        return bulk.queue[0].enqueued + max_delay_s - now

    def take(self, now: float) -> list[Part]:
        """The next batch: realtime pairs first, then bulk ones up to the bulk limit. A request's pairs
        stay together (the first request is taken whatever its size), but for a bulk request larger
        than a bulk limit below max_batch_size: a part of it is taken, the rest stays at the head."""
        batch: list[Part] = []
        for lane in self.lanes.values():
            # Bulk pairs fill a batch only up to the bulk limit, counting the realtime pairs in it.
            limit = self.max_batch_size if lane.name == REALTIME else self.bulk_limit(now)
            self._fill(batch, lane, limit, split=limit < self.max_batch_size)
        self._count_overtaking(batch)
        return batch

    @staticmethod
    def _fill(batch: list[Part], lane: Lane, limit: int, *, split: bool) -> None:
        pairs = sum(p.pairs for p in batch)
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
            batch.append(Part(head, head.taken, head.taken + rows))
            head.taken += rows
            lane.queued_pairs -= rows
            if not head.remaining:
                lane.queue.popleft()
            pairs += rows

    def _count_overtaking(self, batch: list[Part]) -> None:
        """The bulk pairs still queued that arrived before a realtime request of this batch."""
        realtime = [p.pending for p in batch if p.pending.lane.name == REALTIME]
        if not realtime:
            return
        self.realtime_served += len(realtime)
        first = min(p.enqueued for p in realtime)
        self.overtaken_pairs += sum(p.remaining for p in self.bulk.queue if p.enqueued < first)
