"""service.serving.tracing: on only with an OTLP endpoint; off, nothing is made; on, spans nest
under the current one and past intervals keep their monotonic times (the SDK's in-memory exporter)."""

from __future__ import annotations

import time

from opentelemetry.sdk.trace import TracerProvider
from opentelemetry.sdk.trace.export import SimpleSpanProcessor
from opentelemetry.sdk.trace.export.in_memory_span_exporter import InMemorySpanExporter

from service.serving.tracing import Tracing, wanted


def test_an_otlp_endpoint_turns_it_on_and_the_sdk_switch_off() -> None:
    assert not wanted({})
    assert wanted({"OTEL_EXPORTER_OTLP_ENDPOINT": "http://127.0.0.1:4318"})
    assert wanted({"OTEL_EXPORTER_OTLP_TRACES_ENDPOINT": "http://127.0.0.1:4318/v1/traces"})
    assert not wanted({"OTEL_EXPORTER_OTLP_ENDPOINT": "http://127.0.0.1:4318", "OTEL_SDK_DISABLED": "true"})
    assert not Tracing.from_environment({}).enabled


def test_off_makes_nothing() -> None:
    tracing = Tracing()
    with tracing.span("parse", pairs=1):
        pass
    tracing.intervals([("queue wait", 1.0, 2.0)], batch_id=1)
    tracing.shutdown()
    assert tracing.provider is None


def test_on_spans_nest_and_intervals_keep_their_times() -> None:
    exporter = InMemorySpanExporter()
    provider = TracerProvider()
    provider.add_span_processor(SimpleSpanProcessor(exporter))
    tracing = Tracing(provider)
    now = time.monotonic()
    with tracing.span("request"):
        with tracing.span("decode", pairs=2):
            pass
        tracing.intervals(
            [("queue wait", now - 0.5, now - 0.25), ("engine call", now - 0.25, now - 0.05)], batch_id=7, batch_size=3
        )
    spans = {s.name: s for s in exporter.get_finished_spans()}
    request = spans["request"].context.span_id
    assert spans["decode"].parent.span_id == request
    assert spans["decode"].attributes["vitapes.pairs"] == 2
    call = spans["engine call"]
    assert call.parent.span_id == request
    assert dict(call.attributes) == {"vitapes.batch.id": 7, "vitapes.batch.size": 3}
    assert abs((call.end_time - call.start_time) / 1e9 - 0.2) < 1e-3
    assert abs(call.end_time / 1e9 - (time.time() - 0.05)) < 0.5  # monotonic mapped onto the wall clock
    assert spans["queue wait"].end_time == call.start_time  # adjacent intervals meet exactly
