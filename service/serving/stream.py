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

Memory: a frame's message is charged to the service's memory budget for request bodies
(service/serving/memory_budget.py) from put() until it is answered, as an HTTP body is, and a frame
that does not fit is answered dropped. An answered frame lets go of its message at once, while its
answer waits for the frames before it. A client that sends but does not read its answers is not
read either once `max_unsent` of its frames wait to be answered or sent (`room()`), so the
operating system's buffers hold it back instead of the server's memory.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

from service.errors import DeadlineExceeded, DomainError, Internal, QueueFull, answer_of
from service.serving import request_context
from service.serving.access_log import Exchange, log_access
from service.serving.caller import Caller
from service.serving.lanes import BULK
from service.serving.memory_budget import BODY_MEMORY_FACTOR, MemoryBudget

logger = logging.getLogger(__name__)

Frame = TypeVar("Frame")  # a message as the transport parsed it
Answer = TypeVar("Answer")  # what the transport sends back

DROP_ERRORS = (DeadlineExceeded, QueueFull)  # backpressure: dropped, not failed
MAX_UNSENT = 32  # frames not yet sent back to a client, before its next frames are not read


@dataclass(frozen=True)
class Answers(Generic[Frame, Answer]):
    """How a transport answers its frames: computed, dropped (with the reason), or failed."""

    compute: Callable[[Frame], Awaitable[Answer]]
    dropped: Callable[[Frame, str], Answer]
    failed: Callable[[Frame, DomainError], Answer]


@dataclass(frozen=True)
class FrameLog(Generic[Frame]):
    """How a stream's computed frames are logged: each gets a request id (in its log lines) and one
    access-log line, as an HTTP request does; `method` and `path` name the stream in it."""

    method: str
    path: str
    size: Callable[[Frame], int]  # the frame's bytes in


def frame_caller(deadline_s: float, received: float, priority: str = BULK) -> Caller:
    """A frame's caller: its deadline counts from its arrival (`received`, time.monotonic()), so the
    time it waited in the stream's slot is spent. A client gone cancels the stream's tasks."""
    return Caller(max(0.0, deadline_s - (time.monotonic() - received)), priority=priority)


@dataclass(frozen=True)
class Charge(Generic[Frame]):
    """What a stream's frames cost the memory budget: BODY_MEMORY_FACTOR x their `size` in bytes."""

    budget: MemoryBudget
    size: Callable[[Frame], int]


@dataclass(eq=False)
class _Slot(Generic[Frame, Answer]):
    frame: Frame | None  # None once answered: its message is not needed any more
    charged: int = 0  # bytes of the memory budget, released when answered
    answer: asyncio.Future[Answer] = field(default_factory=lambda: asyncio.get_running_loop().create_future())


class FrameStream(Generic[Frame, Answer]):
    """Feed frames with put(); answers are sent, in order, through `send`."""

    def __init__(
        self,
        answers: Answers[Frame, Answer],
        send: Callable[[Answer], Awaitable[None]],
        window: int = 2,
        charge: Charge[Frame] | None = None,
        max_unsent: int = MAX_UNSENT,
        log: FrameLog[Frame] | None = None,
    ) -> None:
        self.answers, self.window, self.charge, self.max_unsent = answers, window, charge, max_unsent
        self.log = log
        self._send = send
        self._order: deque[_Slot[Frame, Answer]] = deque()  # every frame not yet sent, in order
        self._running: set[asyncio.Task[None]] = set()
        self._waiting: _Slot[Frame, Answer] | None = None
        self._more = asyncio.Event()
        self._sent = asyncio.Event()
        self._closing = False
        self._sender = asyncio.create_task(self._send_in_order(), name="stream-sender")
        self.received = self.answered = self.dropped = 0

    async def room(self) -> None:
        """Return once fewer than `max_unsent` answers wait to be sent (or sending has ended): a
        transport awaits this before it reads the next frame."""
        while len(self._order) >= self.max_unsent and not self._sender.done():
            self._sent.clear()
            waiter = asyncio.ensure_future(self._sent.wait())
            try:
                await asyncio.wait((waiter, self._sender), return_when=asyncio.FIRST_COMPLETED)
            finally:
                waiter.cancel()

    def put(self, frame: Frame) -> None:
        """A new frame: computed now if the window has room, else it takes the waiting slot."""
        self.received += 1
        slot: _Slot[Frame, Answer] = _Slot(frame)
        self._order.append(slot)
        self._more.set()
        if not self._charge(slot):
            return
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
        for slot in self._order:
            self._release(slot)

    def _charge(self, slot: _Slot[Frame, Answer]) -> bool:
        """Charge the frame's message to the memory budget; answer it dropped if it does not fit."""
        if self.charge is None or slot.frame is None:
            return True
        budget, cost = self.charge.budget, self.charge.size(slot.frame) * BODY_MEMORY_FACTOR
        if budget.try_charge(cost):
            slot.charged = cost
            return True
        self._drop(
            slot,
            f"requests in flight hold {budget.used} of the {budget.total} bytes of memory allowed for "
            "request bodies; send smaller frames or fewer streams",
        )
        return False

    def _settle(self, slot: _Slot[Frame, Answer], answer: Answer) -> None:
        if not slot.answer.done():
            slot.answer.set_result(answer)
        self._release(slot)

    def _release(self, slot: _Slot[Frame, Answer]) -> None:
        slot.frame = None
        if self.charge is not None and slot.charged:
            self.charge.budget.release(slot.charged)
            slot.charged = 0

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
        frame = slot.frame
        assert frame is not None  # a slot is computed before it is answered
        # This task's own request context: the frame's log lines name its id.
        context, token = request_context.begin(request_context.request_id_from(None))
        exchange, started = Exchange(status=200), time.monotonic()
        try:
            answer = await self.answers.compute(frame)
        except DROP_ERRORS as exc:
            exchange.status = answer_of(exc).http
            self._drop(slot, exc.message)
            return
        except DomainError as exc:
            exchange.status = answer_of(exc).http
            answer = self.answers.failed(frame, exc)
        except asyncio.CancelledError:
            exchange.status = 499  # the client left (nginx's code): nobody reads the answer
            raise
        except Exception:  # a client never sees a stack trace; the log has it
            logger.exception("a stream's frame failed")
            internal = Internal()
            exchange.status = answer_of(internal).http
            answer = self.answers.failed(frame, internal)
        finally:
            if self.log is not None:
                exchange.bytes_in = self.log.size(frame)
                log_access(self.log.method, self.log.path, exchange, context, started)
            request_context.end(token)
        self._settle(slot, answer)

    def _drop(self, slot: _Slot[Frame, Answer], reason: str) -> None:
        if slot.frame is None or slot.answer.done():
            return  # answered already
        self.dropped += 1
        self._settle(slot, self.answers.dropped(slot.frame, reason))

    async def _send_in_order(self) -> None:
        while True:
            while self._order:
                answer = await self._order[0].answer
                await self._send(answer)
                self._order.popleft()  # after the send: an answer being sent still counts as unsent
                self.answered += 1
                self._sent.set()
            if self._closing:
                return
            self._more.clear()
            await self._more.wait()


async def cancel_quietly(stream: FrameStream[Any, Any] | None) -> None:
    if stream is not None:
        with contextlib.suppress(Exception):
            await stream.cancel()
