"""The one path every computing route takes: admit -> read and parse -> reserve -> decode -> submit
-> (the route's own postprocess) -> observe. Each step after admission is a span when tracing is on
(service/serving/tracing.py).

/predict, /embed, POST /references and KServe's infer differ only in how a body becomes `Work`
(how many pairs, and how rows of them become the model's input tensors) and in what they make of
the outputs. Admission is the same for all: a full queue is refused before the body is read, and
room for the request's pairs is reserved before anything is decoded.
"""

from __future__ import annotations

import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

import numpy as np
from fastapi import Request

from service.serving import request_context
from service.serving.batcher import BatchResult
from service.serving.dispatch import Caller, http_caller, submit
from service.serving.pipeline import RawPair
from service.serving.state import AppState, Loaded
from service.serving.tracing import Tracing

Decode = Callable[[int, int], Awaitable[dict[str, np.ndarray]]]


@dataclass(frozen=True)
class Work:
    """`count` pairs to compute; decode(start, stop) -> the model's inputs for rows [start, stop),
    each (stop - start, ...) float32. Decoding is where the cost is, so it runs after admission."""

    count: int
    decode: Decode


@dataclass(frozen=True)
class Computed:
    """The outputs of a request's pairs in order; `result` is the batch of its last chunk (timing)."""

    outputs: dict[str, np.ndarray]
    result: BatchResult
    pairs: int
    started: float


class RequestPath:
    """Admission, reservation, decoding and submission for the routes of one app."""

    def __init__(self, state: AppState) -> None:
        self.state = state

    def admit(self) -> tuple[Loaded, float]:
        """-> the loaded model and the request's start (time.monotonic()), or NotReady/QueueFull now,
        before the body is read: the costliest part of a refusal under overload."""
        started = time.monotonic()
        loaded = self.state.require()
        loaded.batcher.refuse_if_full()
        return loaded, started

    async def compute(
        self, request: Request | Caller, loaded: Loaded, work: Work, started: float, chunk: int | None = None
    ) -> Computed:
        """Reserve room, decode off the loop, submit, and wait; `chunk` pairs per submission at most
        (a registration of many references), all within the request's one deadline. `request`: the
        HTTP request, or the caller of another transport (gRPC)."""
        caller = request if isinstance(request, Caller) else http_caller(request, self.state.settings)
        context = request_context.current()
        if context is not None:
            context.model, context.pairs = f"{loaded.bundle.name}:{loaded.bundle.manifest.version}", work.count
        deadline = started + caller.timeout_s
        step = chunk or work.count
        parts: list[dict[str, np.ndarray]] = []
        result: BatchResult | None = None
        tracing = self.state.tracing
        for start in range(0, work.count, step):
            stop = min(start + step, work.count)
            reservation = loaded.batcher.reserve(stop - start)
            try:
                with tracing.span("decode", pairs=stop - start):
                    tensors = await work.decode(start, stop)
                result = await submit(caller, loaded.batcher, tensors, deadline - time.monotonic(), reservation)
            finally:
                reservation.release()
            _trace_batch(tracing, result)
            parts.append(result.outputs)
        assert result is not None, "a request has at least one pair (the schema's minItems)"
        outputs = parts[0] if len(parts) == 1 else {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        return Computed(outputs, result, work.count, started)

    def served(self, endpoint: str, computed: Computed) -> dict[str, float | int]:
        """Record a computed request for /stats and /metrics -> the response's `timing`."""
        r = computed.result
        total_ms = (time.monotonic() - computed.started) * 1000
        self.state.metrics.observe_served(endpoint, computed.pairs, total_ms)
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

    async def decode(start: int, stop: int) -> dict[str, np.ndarray]:
        return await loaded.preprocessor.tensors(pairs[start:stop])

    return Work(len(pairs), decode)
