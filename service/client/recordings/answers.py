"""What a run hands its output file: one `Answer` a pair computed, the input frames to copy, and the
`Store` both outputs (parquet_out, mcap_out) are."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

from service.protocol.answers import ModelRef, PairResult

if TYPE_CHECKING:
    from service.client.recordings.source import Frame

__all__ = ["Answer", "Store"]


@dataclass(frozen=True)
class Answer:
    stamp_ns: int  # the tactile frame's header stamp
    camera_stamp_ns: int  # its camera frame's
    model: ModelRef
    result: PairResult  # as /predict answers the pair, with its embedding


class Store(Protocol):
    """OUT and its shards beside it (OUT.parts/): answers are added in the tactile frames' order, written
    in shards, and `merge` rewrites OUT from itself and the shards."""

    def last_stamp(self) -> int | None:
        """The stamp of the last answer OUT and its shards hold (None: none), after checking that
        each file was written by this command with the same settings."""
        ...

    def copied(self, topic: str) -> int:
        """How many of `topic`'s messages OUT and its shards hold (--with-inputs)."""
        ...

    def add_answer(self, answer: Answer) -> None: ...

    def add_input(self, frame: Frame) -> None: ...

    def flush(self) -> None:
        """What was added into a shard of its own, written whole."""
        ...

    def merge(self) -> int:
        """OUT rewritten from itself and the shards, the shards removed; returns the answers OUT holds."""
        ...
