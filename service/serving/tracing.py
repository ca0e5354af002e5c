"""OpenTelemetry traces of the request path, exported over OTLP/HTTP.

On when OTEL_EXPORTER_OTLP_ENDPOINT (or OTEL_EXPORTER_OTLP_TRACES_ENDPOINT) is set, as the
OpenTelemetry SDK's own variables say (OTEL_SERVICE_NAME, OTEL_RESOURCE_ATTRIBUTES,
OTEL_BSP_SCHEDULE_DELAY and the exporter's headers, timeout and compression apply as documented
there); OTEL_SDK_DISABLED=true turns it off again. Off, no span is made at all: every call here
returns at once, and the SDK is not even imported.

Each request's server span (the FastAPI instrumentation, which continues a W3C `traceparent`) gets
children for parse, decode, queue wait, the engine call, postprocess with the gallery search, and
encode. The engine call of a batch is one interval shared by its requests: each request's
`engine call` span has the batch's id, size, start and end, so spans with one `vitapes.batch.id`
are the same call seen from each request.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Mapping
from typing import Any, cast

from opentelemetry import trace

ENDPOINT_VARIABLES = ("OTEL_EXPORTER_OTLP_ENDPOINT", "OTEL_EXPORTER_OTLP_TRACES_ENDPOINT")
AttributeValue = str | int | float | bool
_OFF = contextlib.nullcontext()  # reusable: what span() returns when tracing is off


def wanted(environ: Mapping[str, str]) -> bool:
    """Tracing is asked for by an OTLP endpoint, unless the SDK is disabled."""
    if environ.get("OTEL_SDK_DISABLED", "").strip().lower() == "true":
        return False
    return any(environ.get(name) for name in ENDPOINT_VARIABLES)


class Tracing:
    """The service's tracer, or nothing when tracing is off."""

    def __init__(self, provider: Any = None) -> None:
        self.provider = provider  # an opentelemetry.sdk.trace.TracerProvider, or None: off
        self._tracer: trace.Tracer | None = provider.get_tracer("vitapes") if provider is not None else None

    @property
    def enabled(self) -> bool:
        return self._tracer is not None

    @classmethod
    def from_environment(cls, environ: Mapping[str, str] = os.environ) -> Tracing:
        if not wanted(environ):
            return cls()
        # Imported only when on: a service without an endpoint never loads the SDK or the exporter.
        from opentelemetry.exporter.otlp.proto.http.trace_exporter import OTLPSpanExporter
        from opentelemetry.sdk.resources import SERVICE_NAME, Resource
        from opentelemetry.sdk.trace import TracerProvider
        from opentelemetry.sdk.trace.export import BatchSpanProcessor

        named = "OTEL_SERVICE_NAME" in environ or "service.name=" in environ.get("OTEL_RESOURCE_ATTRIBUTES", "")
        # Resource.create reads both variables; an attribute given here would override them.
        provider = TracerProvider(resource=Resource.create({} if named else {SERVICE_NAME: "vitapes"}))
        provider.add_span_processor(BatchSpanProcessor(OTLPSpanExporter()))
        return cls(provider)

    def span(self, name: str, **attributes: AttributeValue) -> contextlib.AbstractContextManager[Any]:
        """A child of the current span around a block (a shared no-op block when off)."""
        if self._tracer is None:
            return _OFF
        block = self._tracer.start_as_current_span(name, attributes=_named(attributes))
        return cast(contextlib.AbstractContextManager[Any], block)

    def intervals(self, steps: list[tuple[str, float, float]], **attributes: AttributeValue) -> None:
        """Children of the current span for past intervals (name, start, end) in time.monotonic()
        seconds: queue wait and the engine call happen in the batcher's task, not the request's.
        One clock offset for all, so that adjacent intervals meet exactly."""
        if self._tracer is None:
            return
        to_ns = time.time_ns() - time.monotonic_ns()
        for name, start, end in steps:
            span = self._tracer.start_span(name, start_time=int(start * 1e9) + to_ns, attributes=_named(attributes))
            span.end(end_time=int(end * 1e9) + to_ns)

    def shutdown(self) -> None:
        """Export what is still buffered (at most the exporter's timeout) and stop."""
        if self.provider is not None:
            self.provider.shutdown()


def _named(attributes: Mapping[str, AttributeValue]) -> dict[str, AttributeValue]:
    return {f"vitapes.{key.replace('_', '.')}": value for key, value in attributes.items()}
