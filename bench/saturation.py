"""The service against its own engine, in one run: the three service figures of docs/performance.md.

1. service pairs/s at saturation (closed loop, high concurrency) / raw engine pairs/s at max batch;
2. service p50 at concurrency 1 / raw engine latency at batch 1;
3. behaviour at 4x saturation (open loop): p99 of accepted requests, share of 503s, other errors.
Raw figures come from the same engine as the server's (runtime, precision, model file, threads; read
from its /model), built by service.engines in a child process. The host's speed drifts (a shared
machine: the raw engine has moved from 51 to 74 pairs/s within one run), so figures 1 and 2 are
taken in `--rounds` interleaved rounds, raw engine, then the HTTP levels, then the raw engine again
(each raw measurement closes one round and opens the next): each round's ratio is its HTTP figure
against the mean of the raw figures on either side, and the report gives the median over rounds
(and every round, with how far its two raw figures are apart). During each saturation level the
server's CPU time is read per thread group from /proc (bench.threadcpu: engine, decode, event loop,
parse), and with /stats' `cpu_ms` the CPU milliseconds each pair cost by stage (parse, decode,
resize, normalise, the engine, postprocess, the event loop), which show where the cores went when
the service falls short of its engine. `--images` may be any folder of pairs: `python -m
bench.frames` writes the example pairs at another size (640x480 frames, or the model's input).

    python -m bench.saturation --url http://127.0.0.1:8000 --bundle models/vitapes-tag-synth --rounds 3 \
        --out out/saturation
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing
import sys
import threading
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import httpx
import numpy as np

from bench import loadtest, threadcpu
from bench.engine import engine_runner, real_inputs, time_interleaved
from service.engines import open_engine
from service.settings import Settings
from vitapes_bundle.bundle import load_bundle


def raw_engine(
    bundle_dir: Path, engine: dict[str, Any], threads: int, images: Path, max_batch: int, repeats: int
) -> dict[str, float]:
    """The raw engine in a child process: its runtime threads (OpenVINO's stay alive and poll) must not
    compete with the server while the HTTP levels run."""
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
        return pool.submit(_raw_engine, bundle_dir, engine, threads, images, max_batch, repeats).result()


def _raw_engine(
    bundle_dir: Path, engine: dict[str, Any], threads: int, images: Path, max_batch: int, repeats: int
) -> dict[str, float]:
    bundle = load_bundle(bundle_dir)
    settings = Settings(
        model_dir=bundle_dir,
        runtime=engine["runtime"],
        precision=engine["precision"],
        intra_op_threads=threads,
        max_batch_size=max_batch,
        max_pairs_per_request=max_batch,
        max_queue_pairs=max(64, max_batch),
        engine_workers=int(engine.get("streams", 1)),
    )
    runner = engine_runner(open_engine(settings, bundle)[0])
    v, t = real_inputs(bundle, images, max_batch)
    times = time_interleaved({"raw": runner}, v, t, sorted({1, max_batch}), repeats)
    b1, bmax = float(np.median(times[("raw", 1)])), float(np.median(times[("raw", max_batch)]))
    return {"batch1_ms": b1 * 1000, "max_batch_pairs_per_s": max_batch / bmax, "max_batch": max_batch}


class ServerCpu(threading.Thread):
    """Per-thread-group CPU of the server (found by its listening port) during a level, and the
    CPU milliseconds each pair cost by stage (/stats' `cpu_ms` read before and after)."""

    def __init__(self, url: str, start_after_s: float, seconds: float) -> None:
        super().__init__(daemon=True)
        self.url = url
        self.pid = threadcpu.listening_pid(int(urlparse(url).port or 80))
        self.start_after_s, self.seconds = start_after_s, seconds
        self.shares: dict[str, float] | None = None
        self.per_pair_ms: dict[str, float] | None = None
        self.start()

    def run(self) -> None:
        threading.Event().wait(self.start_after_s)
        before = _stage_reading(self.url)
        if self.pid is None:  # another user's process, or not Linux: the thread shares are left out
            threading.Event().wait(self.seconds)
        else:
            self.shares = threadcpu.measure(self.pid, self.seconds)
        self.per_pair_ms = per_pair_ms(before, _stage_reading(self.url), self.shares, self.seconds)


def _stage_reading(url: str) -> tuple[int, dict[str, float]]:
    stats = httpx.get(f"{url}/stats", timeout=10).json()
    return int(stats["totals"]["pairs"]), dict(stats.get("cpu_ms", {}))


def per_pair_ms(
    before: tuple[int, dict[str, float]],
    after: tuple[int, dict[str, float]],
    shares: dict[str, float] | None,
    seconds: float,
) -> dict[str, float] | None:
    """CPU milliseconds per pair served between two readings: each timed stage (parse, decode,
    resize, normalise, postprocess), and from the thread shares the engine (its group less the
    postprocess, whose thread is unnamed and so counted there), the event loop (body reading,
    HTTP, the answer) and the decoding threads' total (the stages plus the pool's own overhead)."""
    pairs = after[0] - before[0]
    if pairs <= 0:
        return None
    figures = {stage: round((after[1][stage] - before[1].get(stage, 0.0)) / pairs, 3) for stage in after[1]}
    if shares is not None:

        def group_ms(group: str) -> float:
            return shares.get(group, 0.0) / 100 * seconds * 1000 / pairs

        figures["engine"] = round(group_ms("engine") - figures.get("postprocess", 0.0), 3)
        figures["event_loop"] = round(group_ms("event loop"), 3)
        figures["decode_threads"] = round(group_ms("decode"), 3)
        figures["parse_thread"] = round(group_ms("parse"), 3)
    return figures


def http_level(url: str, images: str, out: Path, extra: list[str], prepared: bool = False) -> dict[str, Any]:
    flags = ["--prepared"] if prepared else []
    args = loadtest.parse_args(["--url", url, "--images", images, "--out", str(out), "--quiet", *flags, *extra])
    report = asyncio.run(loadtest.run(args))
    loadtest.write_outputs(report, out)
    level: dict[str, Any] = report["levels"][0]
    return level


def round_figures(
    raw_before: dict[str, float],
    raw_after: dict[str, float],
    c1: dict[str, Any],
    sat: dict[str, Any],
    cpu: dict[str, float] | None,
    cpu_per_pair: dict[str, float] | None = None,
) -> dict[str, Any]:
    """One round: the HTTP levels against the mean of the raw engine measured just before and after."""
    before, after = raw_before["max_batch_pairs_per_s"], raw_after["max_batch_pairs_per_s"]
    raw_pps, raw_b1 = (before + after) / 2, (raw_before["batch1_ms"] + raw_after["batch1_ms"]) / 2
    return {
        "raw_pairs_per_s": [round(before, 2), round(after, 2)],
        "raw_drift": round(abs(before - after) / raw_pps, 3),  # how far the host moved within the round
        "service_pairs_per_s": sat["pairs_per_s"],
        "saturation_ratio": round(sat["pairs_per_s"] / raw_pps, 3),
        "saturation_p50_ms": sat["latency_ms"]["p50"],
        "saturation_p99_ms": sat["latency_ms"]["p99"],
        "server_cpu_core_percent": cpu,
        "server_cpu_ms_per_pair": cpu_per_pair,
        "raw_batch1_ms": [round(raw_before["batch1_ms"], 2), round(raw_after["batch1_ms"], 2)],
        "service_c1_p50_ms": c1["latency_ms"]["p50"],
        "concurrency_1_gap_ms": round(c1["latency_ms"]["p50"] - raw_b1, 2),
    }


def _median(rounds: list[dict[str, Any]], key: str) -> float:
    return round(float(np.median([r[key] for r in rounds])), 3)


def _median_per_pair(rounds: list[dict[str, Any]]) -> dict[str, float]:
    """Each stage's CPU ms per pair, the median over the rounds that measured it."""
    readings = [r["server_cpu_ms_per_pair"] for r in rounds if r["server_cpu_ms_per_pair"]]
    stages = {stage for reading in readings for stage in reading}
    return {s: round(float(np.median([r[s] for r in readings if s in r])), 3) for s in sorted(stages)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m bench.saturation", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--url", default="http://127.0.0.1:8000")
    p.add_argument("--bundle", required=True, help="the bundle the server serves")
    p.add_argument("--images", default="data/eval_gelsight")
    p.add_argument("--threads", type=int, default=2, help="as the server's VITAPES_INTRA_OP_THREADS")
    p.add_argument("--duration", type=float, default=15.0, help="seconds per HTTP level")
    p.add_argument("--rounds", type=int, default=3, help="interleaved rounds of raw engine and HTTP levels")
    p.add_argument("--saturation-concurrency", type=int, default=32)
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument(
        "--prepared", action="store_true", help="--images are prepared frames (bench.frames --prepared): say so"
    )
    p.add_argument("--out", default="out/saturation")
    args = p.parse_args(argv)
    if not loadtest.is_loopback(args.url):
        p.error("bench.saturation loads loopback servers only")
    if args.rounds < 1:
        p.error("--rounds must be at least 1")
    out = Path(args.out)
    model = httpx.get(f"{args.url}/model", timeout=10).json()
    stats = httpx.get(f"{args.url}/stats", timeout=10).json()
    engine, max_batch = model["engine"], int(stats["engine"]["max_batch_size"])
    timeout_ms = float(stats["engine"]["request_timeout_ms"])

    def raw() -> dict[str, float]:
        return raw_engine(Path(args.bundle), engine, args.threads, Path(args.images), max_batch, args.repeats)

    raws, rounds = [raw()], []
    for r in range(args.rounds):
        c1 = http_level(
            args.url,
            args.images,
            out / f"round{r}" / "c1",
            ["--concurrency", "1", "--duration", str(args.duration)],
            args.prepared,
        )
        cpu = ServerCpu(args.url, start_after_s=3.0, seconds=max(1.0, args.duration - 2.0))
        sat = http_level(
            args.url,
            args.images,
            out / f"round{r}" / "saturation",
            ["--concurrency", str(args.saturation_concurrency), "--duration", str(args.duration)],
            args.prepared,
        )
        cpu.join()
        raws.append(raw())
        rounds.append(round_figures(raws[-2], raws[-1], c1, sat, cpu.shares, cpu.per_pair_ms))
    sat_rate = float(np.median([r["service_pairs_per_s"] for r in rounds]))
    overload_rate = 4 * sat_rate  # one pair per request
    over = http_level(
        args.url,
        args.images,
        out / "overload",
        ["--concurrency", "", "--rates", f"{overload_rate:.2f}", "--duration", str(args.duration), "--warmup", "0"],
        args.prepared,
    )
    non_503 = {k: v for k, v in over["errors"].items() if k != "503"}
    report = {
        "url": args.url,
        "images": args.images,
        "prepared": args.prepared,
        "engine": f"{engine['runtime']} {engine['precision']}",
        "threads": args.threads,
        "max_batch": max_batch,
        "concurrency": args.saturation_concurrency,
        "rounds": rounds,
        "saturation_ratio_median": _median(rounds, "saturation_ratio"),
        "concurrency_1_gap_ms_median": _median(rounds, "concurrency_1_gap_ms"),
        "server_cpu_ms_per_pair_median": _median_per_pair(rounds),
        "overload": {
            "offered_requests_per_s": round(overload_rate, 2),
            "accepted_p99_ms": over["latency_ms"]["p99"],
            "deadline_ms": timeout_ms,
            "share_503": over["errors"].get("503", 0) / max(1, over["requests"]),
            "other_errors": non_503,
            "accepted_pairs_per_s": over["pairs_per_s"],
            "requests": over["requests"],
        },
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "saturation.json").write_text(json.dumps(report, indent=2) + "\n")
    sys.stdout.write(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
