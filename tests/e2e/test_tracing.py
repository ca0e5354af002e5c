"""OpenTelemetry through a real server: with OTEL_EXPORTER_OTLP_ENDPOINT set, the service exports
its spans over OTLP/HTTP to a real receiver here (the protobuf the OpenTelemetry Collector takes),
continues each caller's W3C traceparent, and names the steps of the request path; requests computed
in one batch share its engine call (batch id, size, start and end)."""

from __future__ import annotations

import secrets
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import httpx
import pytest
from opentelemetry.proto.collector.trace.v1.trace_service_pb2 import (
    ExportTraceServiceRequest,
    ExportTraceServiceResponse,
)

from tests.helpers import ServerProcess

pytestmark = pytest.mark.slow

STEPS = {"parse", "decode", "queue wait", "engine call", "postprocess", "answer"}


class Receiver:
    """An OTLP/HTTP trace receiver on 127.0.0.1: POST /v1/traces, protobuf in, spans kept."""

    def __init__(self) -> None:
        self.spans: list[dict[str, Any]] = []
        self.service_names: set[str] = set()
        receiver = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:  # noqa: N802 (http.server's name)
                body = self.rfile.read(int(self.headers["Content-Length"]))
                receiver.take(ExportTraceServiceRequest.FromString(body))
                answer = ExportTraceServiceResponse().SerializeToString()
                self.send_response(200)
                self.send_header("Content-Type", "application/x-protobuf")
                self.send_header("Content-Length", str(len(answer)))
                self.end_headers()
                self.wfile.write(answer)

            def log_message(self, *args: Any) -> None:
                pass

        self.http = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.http.server_address[1]}"
        threading.Thread(target=self.http.serve_forever, daemon=True).start()

    def take(self, request: ExportTraceServiceRequest) -> None:
        for resource_spans in request.resource_spans:
            for attr in resource_spans.resource.attributes:
                if attr.key == "service.name":
                    self.service_names.add(attr.value.string_value)
            for scope in resource_spans.scope_spans:
                for span in scope.spans:
                    attrs = {a.key: getattr(a.value, a.value.WhichOneof("value")) for a in span.attributes}
                    self.spans.append(
                        {
                            "name": span.name,
                            "trace_id": span.trace_id.hex(),
                            "span_id": span.span_id.hex(),
                            "parent_id": span.parent_span_id.hex(),
                            "start": span.start_time_unix_nano,
                            "end": span.end_time_unix_nano,
                            "attributes": attrs,
                        }
                    )


@pytest.fixture
def receiver() -> Iterator[Receiver]:
    r = Receiver()
    yield r
    r.http.shutdown()


def test_spans_of_two_batched_requests_reach_an_otlp_receiver(
    start_server: Callable[..., ServerProcess], receiver: Receiver, real_pair: tuple[bytes, bytes]
) -> None:
    server = start_server(
        OTEL_EXPORTER_OTLP_ENDPOINT=receiver.url,
        OTEL_SERVICE_NAME="vitapes-under-test",
        OTEL_BSP_SCHEDULE_DELAY="100",
    )
    # Three at once: the first keeps the engine busy, the others queue and usually share the next batch.
    callers = {secrets.token_hex(16): secrets.token_hex(8) for _ in range(3)}  # trace id -> caller's span id
    files = {"visual": ("v.jpg", real_pair[0]), "tactile": ("t.png", real_pair[1])}

    def predict(trace_id: str) -> dict[str, Any]:
        headers = {"traceparent": f"00-{trace_id}-{callers[trace_id]}-01"}
        r = httpx.post(f"{server.url}/predict", files=files, headers=headers, timeout=60)
        assert r.status_code == 200, r.text
        return dict(r.json()["timing"])

    with ThreadPoolExecutor(len(callers)) as pool:
        timings = dict(zip(callers, pool.map(predict, callers), strict=True))
    assert "tracing: spans go to the OTLP endpoint" in server.log()
    assert server.stop() == 0  # the lifespan flushes the last spans before the process ends

    assert receiver.service_names == {"vitapes-under-test"}
    engine_calls = []
    for trace_id, caller_span in callers.items():
        spans = [s for s in receiver.spans if s["trace_id"] == trace_id]  # the caller's trace, continued
        roots = [s for s in spans if s["parent_id"] == caller_span]
        assert [s["name"] for s in roots] == ["POST /predict"], spans
        root = roots[0]
        steps = {s["name"]: s for s in spans if s["parent_id"] == root["span_id"]}
        assert set(steps) >= STEPS, sorted(steps)
        for step in steps.values():
            assert root["start"] <= step["start"] <= step["end"] <= root["end"], step
        call = steps["engine call"]
        assert call["attributes"]["vitapes.batch.size"] == timings[trace_id]["batch_size"]
        assert steps["queue wait"]["end"] == call["start"]
        engine_calls.append(call)
    # However they were batched, the traces say it as the answers do: one pair per request and no
    # other traffic, so as many requests share an engine call's batch id as its batch has pairs, and
    # they see the same call (its start and end, within the clock conversion's microseconds).
    for call in engine_calls:
        same = [
            c for c in engine_calls if c["attributes"]["vitapes.batch.id"] == call["attributes"]["vitapes.batch.id"]
        ]
        assert len(same) == call["attributes"]["vitapes.batch.size"], engine_calls
        assert all(
            abs(c["start"] - call["start"]) < 1_000_000 and abs(c["end"] - call["end"]) < 1_000_000 for c in same
        )
