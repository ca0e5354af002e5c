"""HTTP load test of a running ViTaPEs server, after Triton's perf_analyzer.

Closed loop: for each concurrency level, that many clients send back to back for --duration seconds.
Open loop (--rates): requests arrive as a Poisson process at each rate, whatever the latency.
Each level reports pairs/s, requests/s, latency p50/p90/p95/p99 of successful requests, errors by
status, and the server's own queue/inference time (from the responses' timing and from /stats).
Writes JSON, CSV and a PNG plot. Only loopback targets unless --allow-remote.

    python -m bench.loadtest --url http://127.0.0.1:8000 --concurrency 1,8,32 --duration 10 --out out/load
"""

from __future__ import annotations

import argparse
import asyncio
import csv
import ipaddress
import json
import logging
import random
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import httpx
import numpy as np

from bench.payloads import EXAMPLES, find_pairs, predict_bodies
from bench.wire import Pool, WireError
from service.client import AsyncVitapesClient, VitapesError

logger = logging.getLogger(__name__)
MAX_OPEN_LOOP_IN_FLIGHT = 2048


@dataclass
class Sample:
    start: float
    latency_ms: float
    status: int
    pairs: int
    queue_ms: float = 0.0
    inference_ms: float = 0.0
    batch_size: int = 0
    server_total_ms: float = 0.0  # the server's own timing.total_ms: the rest is HTTP and the client


@dataclass
class Level:
    mode: str
    target: float  # concurrency or rate
    duration_s: float
    samples: list[Sample] = field(default_factory=list)
    server_stats: dict[str, Any] = field(default_factory=dict)


def wait_ready(url: str, timeout_s: float) -> bool:
    """Poll `url`/health/ready until it answers 200 (True) or `timeout_s` passes (False)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            if httpx.get(f"{url}/health/ready", timeout=1).status_code == 200:
                return True
        except httpx.HTTPError:
            pass
        time.sleep(0.3)
    return False


def is_loopback(url: str) -> bool:
    host = urlparse(url).hostname or ""
    try:
        infos = socket.getaddrinfo(host, None)
    except socket.gaierror:
        return False
    return all(ipaddress.ip_address(info[4][0]).is_loopback for info in infos)


async def one_request(pool: Pool, raw: bytes, pairs: int, t0: float, timeout_s: float) -> Sample:
    """One POST /predict on the lean wire client (bench.wire: the generator's own CPU is taken from
    the server it measures)."""
    start = time.perf_counter()
    try:
        reply = await asyncio.wait_for(pool.send(raw), timeout_s)
    except (WireError, TimeoutError):  # connection-level failure
        return Sample(start - t0, (time.perf_counter() - start) * 1000, 0, pairs)
    latency = (time.perf_counter() - start) * 1000
    if reply.status != 200:
        return Sample(start - t0, latency, reply.status, pairs)
    t = reply.json()["timing"]
    return Sample(start - t0, latency, 200, pairs, t["queue_ms"], t["inference_ms"], t["batch_size"], t["total_ms"])


class Progress:
    def __init__(self, label: str, duration: float, enabled: bool) -> None:
        self.label, self.duration, self.enabled = label, duration, enabled
        self.start = time.perf_counter()
        self.last = 0.0

    def update(self, samples: list[Sample], force: bool = False) -> None:
        now = time.perf_counter()
        if not self.enabled or (now - self.last < 0.5 and not force):
            return
        self.last = now
        elapsed = now - self.start
        ok = sum(1 for s in samples if s.status == 200)
        shown = min(elapsed, self.duration)
        sys.stderr.write(
            f"\r{self.label}: {shown:5.1f}/{self.duration:.0f}s  requests {len(samples)}"
            f"  ok {ok}  errors {len(samples) - ok}  {ok / max(elapsed, 1e-9):7.1f} req/s "
        )
        sys.stderr.flush()
        if force:
            sys.stderr.write("\n")


async def closed_loop(
    pool: Pool, bodies: list[bytes], pairs: int, concurrency: int, duration: float, progress: bool, timeout_s: float
) -> list[Sample]:
    samples: list[Sample] = []
    t0 = time.perf_counter()
    end = t0 + duration
    bar = Progress(f"concurrency {concurrency}", duration, progress)

    async def worker(k: int) -> None:
        i = k
        while time.perf_counter() < end:
            samples.append(await one_request(pool, bodies[i % len(bodies)], pairs, t0, timeout_s))
            i += concurrency
            bar.update(samples)

    await asyncio.gather(*(worker(k) for k in range(concurrency)))
    bar.update(samples, force=True)
    return samples


async def open_loop(
    pool: Pool,
    bodies: list[bytes],
    pairs: int,
    rate: float,
    duration: float,
    progress: bool,
    timeout_s: float,
    seed: int = 0,
) -> list[Sample]:
    rng = random.Random(seed)
    samples: list[Sample] = []
    tasks: set[asyncio.Task[None]] = set()
    t0 = time.perf_counter()
    bar = Progress(f"rate {rate:g}/s", duration, progress)
    next_at, i = 0.0, 0

    async def fire(body: bytes) -> None:
        samples.append(await one_request(pool, body, pairs, t0, timeout_s))

    while next_at < duration:
        delay = t0 + next_at - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        if len(tasks) < MAX_OPEN_LOOP_IN_FLIGHT:  # bound memory if the server stalls
            task = asyncio.create_task(fire(bodies[i % len(bodies)]))
            tasks.add(task)
            task.add_done_callback(tasks.discard)
        i += 1
        next_at += rng.expovariate(rate)
        bar.update(samples)
    if tasks:
        await asyncio.wait(tasks, timeout=60)
    bar.update(samples, force=True)
    return samples


def pct(values: list[float], q: float) -> float:
    return round(float(np.percentile(values, q)), 3) if values else 0.0


def summarise(level: Level) -> dict[str, Any]:
    ok = [s for s in level.samples if s.status == 200]
    lat = [s.latency_ms for s in ok]
    errors: dict[str, int] = {}
    for s in level.samples:
        if s.status != 200:
            errors[str(s.status)] = errors.get(str(s.status), 0) + 1
    return {
        "mode": level.mode,
        "target": level.target,
        "duration_s": level.duration_s,
        "requests": len(level.samples),
        "ok": len(ok),
        "requests_per_s": round(len(ok) / level.duration_s, 3),
        "pairs_per_s": round(sum(s.pairs for s in ok) / level.duration_s, 3),
        "latency_ms": {
            "p50": pct(lat, 50),
            "p90": pct(lat, 90),
            "p95": pct(lat, 95),
            "p99": pct(lat, 99),
            "max": round(max(lat), 3) if lat else 0.0,
        },
        "errors": errors,
        "error_share": round(1 - len(ok) / len(level.samples), 4) if level.samples else 0.0,
        "server": {
            "queue_ms_p50": pct([s.queue_ms for s in ok], 50),
            "queue_ms_p99": pct([s.queue_ms for s in ok], 99),
            "inference_ms_p50": pct([s.inference_ms for s in ok], 50),
            "total_ms_p50": pct([s.server_total_ms for s in ok], 50),
            "batch_size_mean": round(float(np.mean([s.batch_size for s in ok])), 3) if ok else 0.0,
            "stats": level.server_stats,
        },
    }


async def run(args: argparse.Namespace) -> dict[str, Any]:
    pairs = find_pairs(Path(args.images) if args.images else EXAMPLES)
    bodies = predict_bodies(pairs, args.pairs_per_request, args.prepared)
    pool = Pool(args.url)  # the load: one keep-alive connection per request in flight
    raws = [pool.predict_request(b) for b in bodies]
    levels: list[Level] = []
    # The project's client for everything but the load itself.
    async with AsyncVitapesClient(http=httpx.AsyncClient(base_url=args.url, timeout=args.timeout)) as client:
        try:
            await client.ready()
        except VitapesError as exc:
            raise SystemExit(f"{args.url} is not ready: {exc}") from None
        model = await client.model()
        if args.warmup > 0:
            await closed_loop(pool, raws, args.pairs_per_request, 2, args.warmup, False, args.timeout)
        plan = [("closed", float(c)) for c in args.concurrency] + [("open", r) for r in args.rates]
        for mode, target in plan:
            if mode == "closed":
                samples = await closed_loop(
                    pool, raws, args.pairs_per_request, int(target), args.duration, not args.quiet, args.timeout
                )
            else:
                samples = await open_loop(
                    pool, raws, args.pairs_per_request, target, args.duration, not args.quiet, args.timeout
                )
            stats = await client.stats()
            levels.append(
                Level(
                    mode,
                    target,
                    args.duration,
                    samples,
                    {
                        "latency": stats.get("latency"),
                        "batches": stats.get("batches"),
                        "throughput": stats.get("throughput"),
                    },
                )
            )
            if args.pause > 0:
                await asyncio.sleep(args.pause)
    pool.close()
    return {
        "url": args.url,
        "model": {"name": model.get("name"), "version": model.get("version"), "engine": model.get("engine")},
        "pairs_per_request": args.pairs_per_request,
        "levels": [summarise(level) for level in levels],
    }


def write_outputs(report: dict[str, Any], out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "loadtest.json", out / "loadtest.csv"]
    paths[0].write_text(json.dumps(report, indent=2) + "\n")
    with paths[1].open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                "mode",
                "target",
                "requests",
                "ok",
                "requests_per_s",
                "pairs_per_s",
                "p50_ms",
                "p90_ms",
                "p95_ms",
                "p99_ms",
                "error_share",
                "errors",
                "server_queue_ms_p50",
                "server_inference_ms_p50",
                "batch_size_mean",
            ]
        )
        for lv in report["levels"]:
            lat, srv = lv["latency_ms"], lv["server"]
            w.writerow(
                [
                    lv["mode"],
                    lv["target"],
                    lv["requests"],
                    lv["ok"],
                    lv["requests_per_s"],
                    lv["pairs_per_s"],
                    lat["p50"],
                    lat["p90"],
                    lat["p95"],
                    lat["p99"],
                    lv["error_share"],
                    json.dumps(lv["errors"]),
                    srv["queue_ms_p50"],
                    srv["inference_ms_p50"],
                    srv["batch_size_mean"],
                ]
            )
    png = plot(report, out / "loadtest.png")
    return paths + ([png] if png else [])


def plot(report: dict[str, Any], path: Path) -> Path | None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        logger.warning("matplotlib is not installed: no plot (pip install matplotlib)")
        return None
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for mode, marker in (("closed", "o-"), ("open", "s--")):
        lv = [x for x in report["levels"] if x["mode"] == mode]
        if not lv:
            continue
        xs = [x["target"] for x in lv]
        axes[0].plot(xs, [x["pairs_per_s"] for x in lv], marker, label=f"{mode} loop")
        for q in ("p50", "p99"):
            axes[1].plot(xs, [x["latency_ms"][q] for x in lv], marker, label=f"{mode} {q}")
    axes[0].set(xlabel="concurrency (closed) / offered requests per s (open)", ylabel="pairs/s", title="throughput")
    axes[1].set(
        xlabel="concurrency (closed) / offered requests per s (open)", ylabel="ms", title="latency", yscale="log"
    )
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(f"{report['model']['name']} at {report['url']}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m bench.loadtest", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--url", default="http://127.0.0.1:8000")
    p.add_argument("--concurrency", default="1,8,32", help="closed-loop levels, comma-separated ('' for none)")
    p.add_argument("--rates", default="", help="open-loop Poisson arrival rates in requests/s, comma-separated")
    p.add_argument("--duration", type=float, default=10.0, help="seconds per level")
    p.add_argument("--warmup", type=float, default=2.0, help="seconds of unmeasured load first")
    p.add_argument("--pause", type=float, default=0.5, help="seconds between levels")
    p.add_argument("--pairs-per-request", type=int, default=1)
    p.add_argument(
        "--prepared", action="store_true", help="--images are prepared frames (bench.frames --prepared): say so"
    )
    p.add_argument(
        "--images",
        default=None,
        help="folder of image pairs (Touch-and-Go layout, or like examples/); default: examples/",
    )
    p.add_argument("--timeout", type=float, default=60.0, help="client timeout per request, s")
    p.add_argument("--out", default="out/loadtest")
    p.add_argument("--allow-remote", action="store_true", help="permit a target that is not loopback")
    p.add_argument("--quiet", action="store_true", help="no live progress line")
    args = p.parse_args(argv)
    args.concurrency = [int(x) for x in args.concurrency.split(",") if x.strip()]
    args.rates = [float(x) for x in args.rates.split(",") if x.strip()]
    if not args.concurrency and not args.rates:
        p.error("give --concurrency and/or --rates")
    if args.duration <= 0 or args.duration > 3600:
        p.error("--duration must be in (0, 3600] seconds")
    if not args.allow_remote and not is_loopback(args.url):
        p.error(f"{args.url} is not a loopback address; pass --allow-remote to load a remote server")
    return args


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)  # one line per request otherwise
    args = parse_args(argv)
    report = asyncio.run(run(args))
    paths = write_outputs(report, Path(args.out))
    for lv in report["levels"]:
        lat = lv["latency_ms"]
        print(
            f"{lv['mode']:6} {lv['target']:>7g}  {lv['pairs_per_s']:8.2f} pairs/s  "
            f"{lv['requests_per_s']:8.2f} req/s  "
            f"p50 {lat['p50']:8.1f} ms  p99 {lat['p99']:8.1f} ms  errors {lv['errors'] or '-'}"
        )
    print("wrote " + ", ".join(str(p) for p in paths))
    return 0


if __name__ == "__main__":
    sys.exit(main())
