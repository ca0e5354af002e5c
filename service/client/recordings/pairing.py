"""Pairing by header stamp, the tactile topic as the master, fed in the recording's order.

The rule (docs/api.md, "A recording: predict-recording"): each tactile frame is paired with the
camera frame whose header stamp is nearest to its own, if that one is at most `slop_ns` away
(|camera - tactile| <= slop; of two at the same distance, the earlier). A tactile frame with none
is skipped. It is message_filters' ApproximateTime with one master topic, but offline: the frames
on both sides of the tactile stamp are weighed (a camera frame read later may be the nearer), and a
camera frame may serve several tactile frames (ApproximateTime uses each message once, which would
drop half the frames of a tactile sensor at twice the camera's rate).

Frames come in the recording's order (log time), so a tactile frame is decided once a camera frame
stamped past its stamp + slop has been read (later camera frames are farther), or at the end. The
tactile stamps must increase: a frame stamped at or before the previous tactile frame (repeated or
out of order) is skipped. Memory stays bounded: camera frames older than the oldest undecided
tactile stamp - slop are dropped, and, as message_filters' queue_size, each side holds at most
QUEUE_SIZE frames (beyond: the oldest undecided tactile frame is decided with what is there, the
oldest camera frame dropped).
"""

from __future__ import annotations

import bisect
from collections import deque
from dataclasses import dataclass
from typing import Generic, TypeVar

__all__ = ["NO_CAMERA", "NOT_AFTER_PREVIOUS", "QUEUE_SIZE", "Paired", "Pairer", "Skipped"]

T = TypeVar("T")
QUEUE_SIZE = 100  # frames held at most on each side (undecided tactile frames; camera frames)
NO_CAMERA = "no camera frame within the slop"
NOT_AFTER_PREVIOUS = "stamped at or before the previous tactile frame"


@dataclass(frozen=True)
class Paired(Generic[T]):
    stamp_ns: int  # the tactile frame's header stamp
    tactile: T
    camera_stamp_ns: int
    camera: T


@dataclass(frozen=True)
class Skipped:
    stamp_ns: int
    reason: str  # NO_CAMERA or NOT_AFTER_PREVIOUS
    nearest_ns: int | None = None  # how far the nearest camera frame was (NO_CAMERA), None if there was none


Decision = Paired[T] | Skipped


class Pairer(Generic[T]):
    """Feed `camera` and `tactile` frames in the recording's order, then `finish`; each call returns
    the tactile frames decided by it, in the tactile topic's order."""

    def __init__(self, slop_ns: int, queue_size: int = QUEUE_SIZE) -> None:
        if slop_ns < 0 or queue_size < 1:
            raise ValueError(f"want slop_ns >= 0 and queue_size >= 1, got {slop_ns} and {queue_size}")
        self.slop_ns, self.queue_size = slop_ns, queue_size
        self._stamps: list[int] = []  # the camera frames held, by stamp
        self._frames: list[T] = []
        self._pending: deque[tuple[int, T]] = deque()  # undecided tactile frames
        self._last: int | None = None  # the previous tactile frame's stamp

    def camera(self, stamp_ns: int, frame: T) -> list[Decision[T]]:
        at = bisect.bisect_right(self._stamps, stamp_ns)  # out of order on its topic: put in its place
        self._stamps.insert(at, stamp_ns)
        self._frames.insert(at, frame)
        decided = self._decide_ready()
        while len(self._stamps) > self.queue_size:
            if self._pending:  # decided before its camera frames go
                decided += self._decide(1)
            else:
                del self._stamps[0], self._frames[0]
        return decided

    def tactile(self, stamp_ns: int, frame: T) -> list[Decision[T]]:
        if self._last is not None and stamp_ns <= self._last:
            return [Skipped(stamp_ns, NOT_AFTER_PREVIOUS)]
        self._last = stamp_ns
        self._pending.append((stamp_ns, frame))
        decided = self._decide_ready()
        if len(self._pending) > self.queue_size:
            decided += self._decide(len(self._pending) - self.queue_size)
        return decided

    def finish(self) -> list[Decision[T]]:
        """The undecided tactile frames, with the camera frames there are: the recording has ended."""
        return self._decide(len(self._pending))

    def _decide_ready(self) -> list[Decision[T]]:
        """The pending frames no camera frame still to come can be nearer to (one past stamp + slop was read)."""
        if not self._stamps:
            return []
        newest = self._stamps[-1]
        ready = 0
        for stamp, _ in self._pending:
            if newest <= stamp + self.slop_ns:
                break
            ready += 1
        return self._decide(ready)

    def _decide(self, count: int) -> list[Decision[T]]:
        decided = [self._pair(*self._pending.popleft()) for _ in range(count)]
        if decided:
            self._forget_camera()
        return decided

    def _pair(self, stamp: int, frame: T) -> Decision[T]:
        at = bisect.bisect_left(self._stamps, stamp)
        near = [i for i in (at - 1, at) if 0 <= i < len(self._stamps)]  # the frames just before and from the stamp
        if not near:
            return Skipped(stamp, NO_CAMERA)
        best = min(near, key=lambda i: (abs(self._stamps[i] - stamp), self._stamps[i]))
        distance = abs(self._stamps[best] - stamp)
        if distance > self.slop_ns:
            return Skipped(stamp, NO_CAMERA, distance)
        return Paired(stamp, frame, self._stamps[best], self._frames[best])

    def _forget_camera(self) -> None:
        """Drop the camera frames no tactile frame to come can pair with: the tactile stamps increase,
        so the next one is after the oldest pending one (or the last one read); the nearest frame
        before that bound stays, as it may be the nearest to it."""
        bound = self._pending[0][0] if self._pending else self._last
        if bound is None:
            return
        keep_from = max(bisect.bisect_left(self._stamps, bound - self.slop_ns) - 1, 0)
        del self._stamps[:keep_from], self._frames[:keep_from]
