"""One open stream of frames (a robot's camera and tactile sensor), whatever its transport:
answers go out in the order the frames came, and backpressure keeps the newest frame.

At most `window` frames of a stream are being computed at once (decoding one while the engine
computes another). A frame that arrives while the window is full waits in a slot of one; a newer
frame takes the slot, and the one it displaces is answered as dropped: a control loop wants the
latest state of the world, not a backlog. A frame whose deadline passes while it is queued, or that
the batcher has no room for, is answered as dropped too, instead of waiting. Other errors answer
that frame only; the stream goes on.

When the client goes away, `cancel()` withdraws the stream's queued and waiting work from the
batcher (service/serving/batcher.py: a cancelled request leaves the queue at once).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

from service.errors import DeadlineExceeded, DomainError, QueueFull

logger = logging.getLogger(__name__)

Frame = TypeVar("Frame")  # a message as the transport parsed it
Answer = TypeVar("Answer")  # what the transport sends back

DROP_ERRORS = (DeadlineExceeded, QueueFull)  # backpressure: dropped, not failed


class InternalError(DomainError):
    """A frame the server failed on (its log has the traceback), as HTTP's 500 `internal`."""

    code = "internal"


@dataclass(frozen=True)
class Answers(Generic[Frame, Answer]):
    """How a transport answers its frames: computed, dropped (with the reason), or failed."""

    compute: Callable[[Frame], Awaitable[Answer]]
    dropped: Callable[[Frame, str], Answer]
    failed: Callable[[Frame, DomainError], Answer]


@dataclass(eq=False)
class _Slot(Generic[Frame, Answer]):
    frame: Frame
    answer: asyncio.Future[Answer] = field(default_factory=lambda: asyncio.get_running_loop().create_future())


class FrameStream(Generic[Frame, Answer]):
    """Feed frames with put(); answers are sent, in order, through `send`."""

    def __init__(
        self, answers: Answers[Frame, Answer], send: Callable[[Answer], Awaitable[None]], window: int = 2
    ) -> None:
        self.answers, self.window = answers, window
        self._send = send
        self._order: deque[_Slot[Frame, Answer]] = deque()  # every frame not yet answered, in order
        self._running: set[asyncio.Task[None]] = set()
        self._waiting: _Slot[Frame, Answer] | None = None
        self._more = asyncio.Event()
        self._closing = False
        self._sender = asyncio.create_task(self._send_in_order(), name="stream-sender")
        self.received = self.answered = self.dropped = 0

    def put(self, frame: Frame) -> None:
        """A new frame: computed now if the window has room, else it takes the waiting slot."""
        self.received += 1
        slot: _Slot[Frame, Answer] = _Slot(frame)
        self._order.append(slot)
        self._more.set()
        if len(self._running) < self.window:
            self._start(slot)
            return
        if self._waiting is not None:
            self._drop(self._waiting, "a newer frame arrived while this one waited (the newest is kept)")
        self._waiting = slot

    async def close(self) -> None:
        """No more frames: wait until every frame is answered and sent."""
        self._closing = True
        self._more.set()
        await self._sender

    async def cancel(self) -> None:
        """The client is gone: withdraw the work in flight, answer nothing more."""
        for task in [*self._running, self._sender]:
            task.cancel()
        await asyncio.gather(*self._running, self._sender, return_exceptions=True)

    def _start(self, slot: _Slot[Frame, Answer]) -> None:
        task = asyncio.create_task(self._compute(slot))
        self._running.add(task)
        task.add_done_callback(self._finished)

    def _finished(self, task: asyncio.Task[None]) -> None:
        self._running.discard(task)
        if self._waiting is not None and len(self._running) < self.window and not task.cancelled():
            slot, self._waiting = self._waiting, None
            self._start(slot)

    async def _compute(self, slot: _Slot[Frame, Answer]) -> None:
        try:
            answer = await self.answers.compute(slot.frame)
        except DROP_ERRORS as exc:
            self._drop(slot, exc.message)
            return
        except DomainError as exc:
            answer = self.answers.failed(slot.frame, exc)
        except asyncio.CancelledError:
            raise
        except Exception:  # a client never sees a stack trace; the log has it
            logger.exception("a stream's frame failed")
            answer = self.answers.failed(slot.frame, InternalError("the server failed on this frame; see its log"))
        if not slot.answer.done():
            slot.answer.set_result(answer)

    def _drop(self, slot: _Slot[Frame, Answer], reason: str) -> None:
        self.dropped += 1
        if not slot.answer.done():
            slot.answer.set_result(self.answers.dropped(slot.frame, reason))

    async def _send_in_order(self) -> None:
        while True:
            while self._order:
                answer = await self._order[0].answer
                self._order.popleft()
                await self._send(answer)
                self.answered += 1
            if self._closing:
                return
            self._more.clear()
            await self._more.wait()


async def cancel_quietly(stream: FrameStream[Any, Any] | None) -> None:
    if stream is not None:
        with contextlib.suppress(Exception):
            await stream.cancel()
