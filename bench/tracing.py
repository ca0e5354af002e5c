"""What tracing costs: the service with tracing off against the same service exporting every span
over OTLP/HTTP (to a sink here that takes and drops them), closed loop, rounds A-B-B-A at each
concurrency, both on ONNX Runtime fp32 so that the engine choice cannot differ; plus the cost of
the calls that tracing off still makes per request (timed in this process).

    python -m bench.tracing --concurrency 1,8 --duration 10 --rounds 2 --out out/tracing
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import threading
import timeit
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

from bench import loadtest
from bench.peer import free_port, level
from service.serving.tracing import Tracing

# The spans a /predict makes: parse, decode, postprocess (three blocks) and the batch's two
# intervals (one check when off).
SPANS_PER_PREDICT = 3


class Sink(BaseHTTPRequestHandler):
    """An OTLP/HTTP endpoint that accepts every export and keeps nothing."""

    def do_POST(self) -> None:  # noqa: N802 (http.server's name)
        self.rfile.read(int(self.headers.get("Content-Length", "0")))
        self.send_response(200)
        self.send_header("Content-Type", "application/x-protobuf")
        self.send_header("Content-Length", "0")
        self.end_headers()

    def log_message(self, *args: Any) -> None:
        pass


def start_service(extra_env: dict[str, str], threads: int) -> tuple[subprocess.Popen[bytes], str]:
    port = free_port()
    env = {
        **os.environ,
        "VITAPES_PORT": str(port),
        "VITAPES_GRPC_PORT": "0",
        "VITAPES_RUNTIME": "onnxruntime",
        "VITAPES_PRECISION": "fp32",
        "VITAPES_INTRA_OP_THREADS": str(threads),
        **extra_env,
    }
    proc = subprocess.Popen(
        [sys.executable, "-m", "service"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    url = f"http://127.0.0.1:{port}"
    if loadtest.wait_ready(url, 120):
        return proc, url
    proc.kill()
    raise SystemExit("a service did not become ready within 120 s")


def off_path_us() -> float:
    """Microseconds that tracing off spends per /predict: its span() blocks and the interval check."""
    tracing = Tracing()

    def one_request() -> None:
        for _ in range(SPANS_PER_PREDICT):
            with tracing.span("step", pairs=1):
                pass
        if tracing.enabled:
            raise AssertionError("tracing should be off here")

    runs = 20_000
    return min(timeit.repeat(one_request, number=runs, repeat=5)) / runs * 1e6


def compare(args: argparse.Namespace) -> dict[str, Any]:
    sink = ThreadingHTTPServer(("127.0.0.1", 0), Sink)
    threading.Thread(target=sink.serve_forever, daemon=True).start()
    endpoint = f"http://127.0.0.1:{sink.server_address[1]}"
    services = {
        "off": start_service({}, args.threads),
        "on": start_service({"OTEL_EXPORTER_OTLP_ENDPOINT": endpoint}, args.threads),
    }
    figures: dict[str, dict[int, list[dict[str, Any]]]] = {"off": {}, "on": {}}
    try:
        for c in [int(x) for x in args.concurrency.split(",")]:
            for r in range(args.rounds):
                for arm in ("off", "on") if r % 2 == 0 else ("on", "off"):  # A-B-B-A
                    out = Path(args.out) / f"{arm}_c{c}_r{r}"
                    result = level(services[arm][1], args.images, c, args.duration, out)
                    if not result["ok"]:
                        raise SystemExit(f"tracing {arm}: no request answered 200 at {c} clients: {result['errors']}")
                    figures[arm].setdefault(c, []).append(result)
                    sys.stderr.write(f"c={c} round {r} tracing {arm}: {result['pairs_per_s']} pairs/s\n")
    finally:
        for proc, _ in services.values():
            proc.terminate()
            proc.wait(timeout=30)
        sink.shutdown()
    rows = []
    for c, off_runs in figures["off"].items():
        on_runs = figures["on"][c]

        def med(runs: list[dict[str, Any]], key: str, sub: str | None = None) -> float:
            return float(statistics.median(r[key][sub] if sub else r[key] for r in runs))

        off_pairs, on_pairs = med(off_runs, "pairs_per_s"), med(on_runs, "pairs_per_s")
        rows.append(
            {
                "concurrency": c,
                "off_pairs_per_s": off_pairs,
                "on_pairs_per_s": on_pairs,
                "on_over_off": round(on_pairs / max(off_pairs, 1e-9), 3),
                "off_p50_ms": med(off_runs, "latency_ms", "p50"),
                "on_p50_ms": med(on_runs, "latency_ms", "p50"),
                "off_p99_ms": med(off_runs, "latency_ms", "p99"),
                "on_p99_ms": med(on_runs, "latency_ms", "p99"),
            }
        )
    return {"rounds": args.rounds, "duration_s": args.duration, "threads": args.threads, "rows": rows}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--concurrency", default="1,8")
    p.add_argument("--duration", type=float, default=10.0, help="seconds per level and round")
    p.add_argument("--rounds", type=int, default=2, help="A-B then B-A: an even number balances drift")
    p.add_argument("--threads", type=int, default=2, help="each service's engine threads")
    p.add_argument("--images", default="examples")
    p.add_argument("--out", default="out/tracing")
    args = p.parse_args(argv)
    report = {"off_path_us_per_predict": round(off_path_us(), 3), **compare(args)}
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "tracing.json").write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
