"""The one path every computing request takes, as six named steps:

    admit -> parse -> decode -> batch -> postprocess -> answer

`admit`, `decode` and `batch` are the same for every endpoint: a full queue is refused before
the body is read (admit), room for the request's pairs is reserved before anything is decoded, the
pairs are decoded off the event loop (decode) and computed by the batcher within the request's one
deadline (batch). `parse`, `postprocess` and `answer` are the endpoint's own
(service/serving/endpoint.py): /predict, /embed, POST /references, KServe's infer over HTTP and
gRPC, and the streams' frames differ only in how a body becomes `Work` and in what they make of the
outputs. Each step after admission is a span when tracing is on (service/serving/tracing.py);
`batch` is two, `queue wait` and `engine call`.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from service.errors import ClientGone
from service.serving import request_context
from service.serving.app_state import AppState
from service.serving.batcher import BatchResult, DynamicBatcher, Reservation
from service.serving.caller import Caller
from service.serving.endpoint import Call, Endpoint, ModelRef, Outcome, Parsed, Timing, Work
from service.serving.lanes import joined
from service.serving.loaded import Loaded
from service.serving.tracing import Tracing


@dataclass(frozen=True)
class Computed:
    """The outputs of a request's pairs in order; `result` is the batch of its last chunk (timing)."""

    outputs: dict[str, np.ndarray]
    result: BatchResult
    pairs: int
    started: float


class RequestPath:
    """The six steps for the endpoints of one app, whatever their transport."""

    def __init__(self, state: AppState) -> None:
        self.state = state

    async def run(self, endpoint: Endpoint[Parsed, Outcome], call: Call[Parsed]) -> Any:
        """admit -> parse -> decode -> batch -> postprocess -> answer. The model version admitted
        computes the request, even if another is swapped in meanwhile (it counts in `in_flight`)."""
        loaded, started = self.admit(call.caller.priority, call.model)
        loaded.in_flight += 1
        try:
            tracing = self.state.tracing
            with tracing.span("parse"):
                parsed = await endpoint.parse(call)
            named = endpoint.model_of(parsed).over(call.model)  # the body's fields win over the URL's
            if named != call.model:
                chosen = self.state.require(named.name, named.version)
                chosen.in_flight += 1
                loaded.in_flight -= 1
                loaded = chosen
            context = request_context.current()
            if context is not None:
                loaded.cpu.add("parse", context.parse_cpu_s)
            work = endpoint.work(loaded, parsed)
            done = await self.compute(call.caller, loaded, work, started, endpoint.chunk)
            with tracing.span("postprocess"):
                outcome = await endpoint.postprocess(loaded, parsed, done.outputs)
            with tracing.span("answer"):
                return endpoint.answer(loaded, parsed, outcome, self.served(endpoint.name, loaded, done))
        finally:
            loaded.in_flight -= 1

    def admit(self, priority: str, model: ModelRef) -> tuple[Loaded, float]:
        """-> the model named (the default one when none is), and the request's start
        (time.monotonic()); or NotReady/QueueFull now, before the body is read: the costliest part
        of a refusal under overload."""
        started = time.monotonic()
        loaded = self.state.require(model.name, model.version)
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
        return Computed(joined(parts), result, work.count, started)

    def served(self, endpoint: str, loaded: Loaded, computed: Computed) -> Timing:
        """Record a computed request for /stats and /metrics -> the answer's `timing`."""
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


async def submit(
    caller: Caller,
    batcher: DynamicBatcher,
    tensors: dict[str, np.ndarray],
    timeout_s: float,
    reservation: Reservation | None = None,
) -> BatchResult:
    """Submit to the batcher; if the caller leaves first, withdraw the request."""
    job = asyncio.ensure_future(batcher.submit(tensors, timeout_s, reservation))
    watcher = asyncio.ensure_future(caller.gone())
    try:
        done, _ = await asyncio.wait({job, watcher}, return_when=asyncio.FIRST_COMPLETED)
    finally:  # also when this task is cancelled (a stream's client gone): nothing left pending
        watcher.cancel()
        if not job.done():
            job.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await job
    if job in done:
        return job.result()
    raise ClientGone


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
