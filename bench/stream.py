"""A control loop's stream beside a saturating bulk load: what the realtime lane buys.

One WebSocket /stream sends a pair at a fixed rate (30 Hz: one robot camera) with the service's
client (`AsyncVitapesClient.stream`); a closed-loop bulk load (bench.loadtest's: `--bulk-clients`
clients of `--bulk-pairs` pairs each, back to back) saturates the batcher. Four phases of
`--duration` seconds, in this order:

1. the stream alone;
2. the bulk load alone (its pairs/s);
3. the stream with priority=realtime beside the bulk load;
4. the same stream with priority=bulk beside it (the lane off, for comparison).

Each stream phase reports p50/p90/p99 of the frames computed (send to answer, on the client), the
frames dropped by backpressure, and errors; each bulk phase its pairs/s and the statuses of its
requests (503: refused, 504: its deadline passed). Only loopback targets; it stops by itself.

    python -m bench.stream --url http://127.0.0.1:8000 --rate 30 --duration 20 --out out/stream
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from bench.loadtest import Sample, closed_loop, is_loopback
from bench.payloads import EXAMPLES, find_pairs, predict_bodies
from bench.wire import Pool
from service.client import AsyncVitapesClient, Pair, StreamAnswer


async def paced(pairs: list[tuple[bytes, bytes]], rate: float, duration: float) -> AsyncIterator[Pair]:
    """A pair every 1/rate seconds for `duration` seconds, on the clock (late sends do not pile up)."""
    start = time.perf_counter()
    for i in range(int(rate * duration)):
        await asyncio.sleep(max(0.0, start + i / rate - time.perf_counter()))
        yield Pair(*pairs[i % len(pairs)])


async def one_stream(
    client: AsyncVitapesClient, pairs: list[tuple[bytes, bytes]], rate: float, duration: float, priority: str
) -> list[StreamAnswer]:
    frames = paced(pairs, rate, duration)
    return [a async for a in client.stream(frames, priority=priority, matches=1, timeout_ms=1000)]


def stream_summary(answers: list[StreamAnswer], rate: float, duration: float) -> dict[str, Any]:
    computed = [a.latency_ms for a in answers if a.response is not None]
    pct = {f"p{q}_ms": round(float(np.percentile(computed, q)), 1) if computed else None for q in (50, 90, 99)}
    return {
        "frames": len(answers),
        "computed": len(computed),
        "dropped": sum(a.dropped for a in answers),
        "errors": sum(a.error is not None for a in answers),
        "rate_hz": rate,
        "duration_s": duration,
        **pct,
    }


def bulk_summary(samples: list[Sample], duration: float) -> dict[str, Any]:
    """The bulk requests' pairs/s (of those answered 200) and every status seen (0: no answer)."""
    ok = [s for s in samples if s.status == 200]
    statuses: dict[str, int] = {}
    for s in samples:
        statuses[str(s.status)] = statuses.get(str(s.status), 0) + 1
    return {
        "requests": len(samples),
        "pairs_per_s": round(sum(s.pairs for s in ok) / duration, 2),
        "statuses": dict(sorted(statuses.items())),
    }


async def run(args: argparse.Namespace) -> dict[str, Any]:
    pairs = find_pairs(Path(args.images) if args.images else EXAMPLES)
    pool = Pool(args.url)
    bulk = [pool.predict_request(b) for b in predict_bodies(pairs, args.bulk_pairs)]
    report: dict[str, Any] = {"url": args.url, "bulk_clients": args.bulk_clients, "bulk_pairs": args.bulk_pairs}

    async def bulk_load() -> list[Sample]:
        return await closed_loop(pool, bulk, args.bulk_pairs, args.bulk_clients, args.duration, False, 30.0)

    async with AsyncVitapesClient(http=httpx.AsyncClient(base_url=args.url, timeout=30.0)) as client:
        await client.ready()
        model = await client.model()
        report["model"] = {"name": model["name"], "version": model["version"], "engine": model.get("engine")}
        await one_stream(client, pairs, args.rate, 2.0, "realtime")  # warm-up, not reported
        say("1/4 the stream alone")
        report["stream_alone"] = stream_summary(
            await one_stream(client, pairs, args.rate, args.duration, "realtime"), args.rate, args.duration
        )
        say("2/4 the bulk load alone")
        report["bulk_alone"] = bulk_summary(await bulk_load(), args.duration)
        for phase, (priority, label) in enumerate((("realtime", "realtime"), ("bulk", "bulk lane")), start=3):
            say(f"{phase}/4 the stream ({label}) beside the bulk load")
            answers, samples = await asyncio.gather(
                one_stream(client, pairs, args.rate, args.duration, priority), bulk_load()
            )
            key = "realtime_beside_bulk" if priority == "realtime" else "bulk_priority_beside_bulk"
            report[key] = {
                "stream": stream_summary(answers, args.rate, args.duration),
                "bulk": bulk_summary(samples, args.duration),
            }
        report["server_lanes"] = (await client.stats()).get("batcher", {}).get("lanes")
    pool.close()
    alone, loaded = report["stream_alone"]["p99_ms"], report["realtime_beside_bulk"]["stream"]["p99_ms"]
    report["p99_under_load_over_alone"] = round(loaded / alone, 2) if alone and loaded else None
    return report


def say(text: str) -> None:
    sys.stderr.write(text + "\n")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m bench.stream", description=__doc__.split("\n\n")[0])
    p.add_argument("--url", default="http://127.0.0.1:8000")
    p.add_argument("--rate", type=float, default=30.0, help="the stream's frames per second")
    p.add_argument("--duration", type=float, default=20.0, help="seconds per phase")
    p.add_argument("--bulk-clients", type=int, default=8, help="closed-loop bulk clients")
    p.add_argument("--bulk-pairs", type=int, default=8, help="pairs per bulk request")
    p.add_argument("--images", help="a folder of pairs (default: examples/)")
    p.add_argument("--out", type=Path, help="write stream.json here")
    args = p.parse_args(argv)
    if not is_loopback(args.url):
        p.error("only loopback targets (127.0.0.1, localhost)")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    report = asyncio.run(run(args))
    text = json.dumps(report, indent=2)
    print(text)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "stream.json").write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
