"""FrameStream (service/serving/stream.py) with fake computations: order, the memory budget, and a
client that does not read its answers."""

from __future__ import annotations

import asyncio
import gc
import weakref
from typing import Any

from service.errors import DomainError
from service.serving.memory_budget import BODY_MEMORY_FACTOR, MemoryBudget
from service.serving.stream import Answers, Charge, FrameStream


class Frame:
    """A message of `size` bytes; computed once `release` is set."""

    def __init__(self, n: int, size: int = 100) -> None:
        self.n, self.size = n, size
        self.release = asyncio.Event()


def answers() -> Answers[Frame, dict[str, Any]]:
    async def compute(frame: Frame) -> dict[str, Any]:
        await frame.release.wait()
        return {"id": frame.n}

    def dropped(frame: Frame, reason: str) -> dict[str, Any]:
        return {"id": frame.n, "dropped": reason}

    def failed(frame: Frame, exc: DomainError) -> dict[str, Any]:
        return {"id": frame.n, "error": exc.message}

    return Answers(compute, dropped, failed)


async def settle() -> None:
    for _ in range(5):
        await asyncio.sleep(0)  # paces the event loop: a turn for the ready tasks, no clock, sure on any CPU


def test_frames_are_charged_until_answered_and_a_frame_that_does_not_fit_is_dropped() -> None:
    async def run() -> tuple[list[dict[str, Any]], list[int]]:
        budget = MemoryBudget(250 * BODY_MEMORY_FACTOR)  # room for two frames of 100 bytes
        sent: list[dict[str, Any]] = []

        async def send(answer: dict[str, Any]) -> None:
            sent.append(answer)

        stream = FrameStream(answers(), send, window=3, charge=Charge(budget, lambda f: f.size))
        frames = [Frame(i) for i in range(3)]
        used = []
        for frame in frames:
            stream.put(frame)
            used.append(budget.used)
        frames[1].release.set()
        await settle()
        used.append(budget.used)  # frame 1 answered: its charge is back
        frames[0].release.set()
        await stream.close()
        used.append(budget.used)
        return sent, used

    sent, used = asyncio.run(run())
    cost = 100 * BODY_MEMORY_FACTOR
    assert used == [cost, 2 * cost, 2 * cost, cost, 0]
    assert [a["id"] for a in sent] == [0, 1, 2]
    assert "dropped" not in sent[0]
    assert "dropped" not in sent[1]
    assert "bytes of memory allowed for request bodies" in sent[2]["dropped"]


def test_an_answered_frame_lets_go_of_its_message_while_its_answer_waits() -> None:
    async def run() -> tuple[bool, list[int]]:
        sent: list[int] = []

        async def send(answer: dict[str, Any]) -> None:
            sent.append(answer["id"])

        stream = FrameStream(answers(), send, window=2)
        first, second = Frame(0), Frame(1)
        gone = weakref.ref(second)
        stream.put(first)
        stream.put(second)
        second.release.set()
        del second
        await settle()
        gc.collect()
        released = gone() is None  # answered, but not sent: frame 0 comes first
        first.release.set()
        await stream.close()
        return released, sent

    released, sent = asyncio.run(run())
    assert released
    assert sent == [0, 1]


def test_a_client_that_does_not_read_is_not_read_past_max_unsent_answers() -> None:
    async def run() -> tuple[bool, bool, int]:
        reading = asyncio.Event()

        async def send(_answer: dict[str, Any]) -> None:
            await reading.wait()  # the client's socket is full until it reads

        budget = MemoryBudget(10**6)
        stream = FrameStream(answers(), send, window=2, charge=Charge(budget, lambda f: f.size), max_unsent=4)
        for i in range(4):
            frame = Frame(i)
            frame.release.set()
            stream.put(frame)
        await settle()
        room = asyncio.ensure_future(stream.room())
        await settle()
        held = not room.done()  # four answers wait: the next frame is not read
        reading.set()
        await asyncio.wait_for(room, 5)
        await stream.close()
        return held, room.done(), budget.used

    held, freed, used = asyncio.run(run())
    assert held
    assert freed
    assert used == 0  # every frame's charge came back, although the answers waited


def test_cancel_gives_back_the_charges_of_frames_not_answered() -> None:
    async def run() -> int:
        async def send(_answer: dict[str, Any]) -> None:
            return None

        budget = MemoryBudget(10**6)
        stream = FrameStream(answers(), send, window=1, charge=Charge(budget, lambda f: f.size))
        for i in range(3):  # one computing, one waiting, one dropped for the newer
            stream.put(Frame(i))
        await settle()
        assert budget.used == 2 * 100 * BODY_MEMORY_FACTOR
        await stream.cancel()
        return budget.used

    assert asyncio.run(run()) == 0
