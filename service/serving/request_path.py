"""The one path every computing request takes, as six named steps:

    admit -> parse -> decode -> batch -> postprocess -> answer

`admit`, `decode` and `batch` are the same for every endpoint: a full queue is refused before
the body is read (admit), room for the request's pairs is reserved before anything is decoded, the
pairs are decoded off the event loop (decode) and computed by the batcher within the request's one
deadline (batch). `parse`, `postprocess` and `answer` are the endpoint's own, given as `Steps`:
/predict, /embed, POST /references, KServe's infer over HTTP and gRPC, and the stream's messages
differ only in how a body becomes `Work` (how many pairs, and how rows of them become the model's
input tensors) and in what they make of the outputs. Each step after admission is a span when
tracing is on (service/serving/tracing.py); `batch` is two, `queue wait` and `engine call`.
"""

from __future__ import annotations

import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import numpy as np
from fastapi import Request

from service.serving import request_context
from service.serving.batcher import BatchResult
from service.serving.dispatch import Caller, http_caller, submit
from service.serving.pipeline import RawPair
from service.serving.state import AppState, Loaded
from service.serving.tracing import Tracing

Decode = Callable[[int, int, str], Awaitable[dict[str, np.ndarray]]]  # (start, stop, the lane)
Parsed = TypeVar("Parsed")  # what an endpoint's parse step makes of its body
Outcome = TypeVar("Outcome")  # what its postprocess step makes of the outputs


@dataclass(frozen=True)
class Work:
    """`count` pairs to compute; decode(start, stop, lane) -> the model's inputs for rows [start, stop),
    each (stop - start, ...) float32 (a realtime request's images are decoded ahead of bulk ones).
    Decoding is where the cost is, so it runs after admission.
    `priority`: the batcher's lane when the body names one (a v2 parameter), else the caller's."""

    count: int
    decode: Decode
    priority: str | None = None


ModelRef = tuple[str | None, str | None]  # a model's name (None: the default model) and version


def _named_in_body(_parsed: Any) -> ModelRef | None:
    return None


@dataclass(frozen=True)
class Steps(Generic[Parsed, Outcome]):
    """An endpoint's own steps.

    parse() -> the parsed request: reads and validates the body, decodes nothing.
    work(loaded, parsed) -> its Work for that model (checked against the model, still decoding nothing).
    postprocess(loaded, parsed, outputs) -> the outcome: softmax, gallery search, a store's write.
    answer(loaded, parsed, outcome, timing) -> the response (`timing` as every answer carries it).
    `model`: the model the URL (path or query) names, known before the body is read; `model_of`:
    the one the parsed body names, if any (it wins). `chunk`: pairs per submission at most (a
    registration of many references), else all at once."""

    endpoint: str  # its name in /stats and /metrics
    parse: Callable[[], Awaitable[Parsed]]
    work: Callable[[Loaded, Parsed], Work]
    postprocess: Callable[[Loaded, Parsed, dict[str, np.ndarray]], Awaitable[Outcome]]
    answer: Callable[[Loaded, Parsed, Outcome, dict[str, float | int]], Any]
    model: ModelRef = (None, None)
    model_of: Callable[[Parsed], ModelRef | None] = _named_in_body
    chunk: int | None = None


@dataclass(frozen=True)
class Computed:
    """The outputs of a request's pairs in order; `result` is the batch of its last chunk (timing)."""

    outputs: dict[str, np.ndarray]
    result: BatchResult
    pairs: int
    started: float


class RequestPath:
    """The six steps for the routes of one app, whatever their transport."""

    def __init__(self, state: AppState) -> None:
        self.state = state

    async def run(self, request: Request | Caller, steps: Steps[Parsed, Outcome]) -> Any:
        """admit -> parse -> decode -> batch -> postprocess -> answer. `request`: the HTTP request,
        or the caller of another transport (gRPC, a stream's message). The model version admitted
        computes the request, even if another is swapped in meanwhile (it counts in `in_flight`)."""
        caller = request if isinstance(request, Caller) else http_caller(request, self.state.settings)
        loaded, started = self.admit(caller.priority, steps.model)
        loaded.in_flight += 1
        try:
            tracing = self.state.tracing
            with tracing.span("parse"):
                parsed = await steps.parse()
            named = steps.model_of(parsed)
            if named is not None:  # the body's fields win over the URL's
                named = (named[0] or steps.model[0], named[1] or steps.model[1])
            if named is not None and named != steps.model:
                chosen = self.state.require(*named)
                chosen.in_flight += 1
                loaded.in_flight -= 1
                loaded = chosen
            done = await self.compute(caller, loaded, steps.work(loaded, parsed), started, steps.chunk)
            with tracing.span("postprocess"):
                outcome = await steps.postprocess(loaded, parsed, done.outputs)
            with tracing.span("answer"):
                return steps.answer(loaded, parsed, outcome, self.served(steps.endpoint, loaded, done))
        finally:
            loaded.in_flight -= 1

    def admit(self, priority: str = "bulk", model: ModelRef = (None, None)) -> tuple[Loaded, float]:
        """-> the model named (the default one when none is), and the request's start
        (time.monotonic()); or NotReady/QueueFull now, before the body is read: the costliest part
        of a refusal under overload."""
        started = time.monotonic()
        loaded = self.state.require(*model)
        loaded.batcher.refuse_if_full(priority)
        return loaded, started

    async def compute(
        self, caller: Caller, loaded: Loaded, work: Work, started: float, chunk: int | None = None
    ) -> Computed:
        """decode and batch: reserve room, decode off the loop, submit, and wait; `chunk` pairs per
        submission at most, all within the request's one deadline."""
        context = request_context.current()
        if context is not None:
            context.model, context.pairs = f"{loaded.bundle.name}:{loaded.bundle.manifest.version}", work.count
        deadline = started + caller.timeout_s
        step = chunk or work.count
        priority = work.priority or caller.priority
        parts: list[dict[str, np.ndarray]] = []
        result: BatchResult | None = None
        tracing = self.state.tracing
        for start in range(0, work.count, step):
            stop = min(start + step, work.count)
            reservation = loaded.batcher.reserve(stop - start, priority)
            try:
                with tracing.span("decode", pairs=stop - start):
                    tensors = await work.decode(start, stop, priority)
                result = await submit(caller, loaded.batcher, tensors, deadline - time.monotonic(), reservation)
            finally:
                reservation.release()
            _trace_batch(tracing, result)
            parts.append(result.outputs)
        assert result is not None, "a request has at least one pair (the schema's minItems)"
        outputs = parts[0] if len(parts) == 1 else {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        return Computed(outputs, result, work.count, started)

    def served(self, endpoint: str, loaded: Loaded, computed: Computed) -> dict[str, float | int]:
        """Record a computed request for /stats and /metrics -> the response's `timing`."""
        r = computed.result
        total_ms = (time.monotonic() - computed.started) * 1000
        self.state.metrics.observe_served(endpoint, computed.pairs, total_ms, loaded.bundle.name)
        context = request_context.current()
        if context is not None:
            context.queue_ms, context.inference_ms = round(r.queue_ms, 3), round(r.inference_ms, 3)
        return {
            "queue_ms": round(r.queue_ms, 3),
            "inference_ms": round(r.inference_ms, 3),
            "total_ms": round(total_ms, 3),
            "batch_size": r.batch_size,
        }


def _trace_batch(tracing: Tracing, r: BatchResult) -> None:
    """The request's wait in the queue and its engine call, the interval its batch shares."""
    if not tracing.enabled:
        return
    queued, started, ended = (
        r.engine_started - r.queue_ms / 1000,
        r.engine_started,
        r.engine_started + r.inference_ms / 1000,
    )
    steps = [("queue wait", queued, started), ("engine call", started, ended)]
    tracing.intervals(steps, batch_id=r.batch_id, batch_size=r.batch_size)


def image_work(loaded: Loaded, pairs: list[RawPair]) -> Work:
    """The work of encoded image pairs: decoded (in the decode pool) only once admitted."""

    async def decode(start: int, stop: int, lane: str) -> dict[str, np.ndarray]:
        return await loaded.preprocessor.tensors(pairs[start:stop], lane)

    return Work(len(pairs), decode)
