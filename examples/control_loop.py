"""A control loop at a fixed rate on one WebSocket /stream, printing its latency percentiles.

A robot's loop reads its camera and its tactile sensor, sends the pair, and acts on the newest
answer. This one reads the example pairs instead (replace `sensor_frames` with your drivers), at
`--rate` Hz in the realtime lane, and prints once a second the frames answered, dropped (the
server keeps the newest frame when frames come faster than it computes) and the round trip's
p50/p90/p99; at the end, the same over the whole run.

    make serve   # in another shell
    .venv/bin/python examples/control_loop.py --rate 30 --seconds 10
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from service.client import Pair, StreamAnswer, VitapesClient

EXAMPLES = Path(__file__).resolve().parent


def sensor_frames(folder: Path, rate: float, seconds: float) -> Iterator[Pair]:
    """The pairs under `folder` in turn, one every 1/rate s on the clock (a late frame does not
    make the next one late): stands in for a camera and a GelSight driver."""
    pairs = [Pair(v.read_bytes(), v.with_name("tactile.png").read_bytes()) for v in sorted(folder.glob("*/visual.jpg"))]
    if not pairs:
        raise SystemExit(f"no */visual.jpg with tactile.png beside it under {folder}")
    start = time.perf_counter()
    for i in range(int(rate * seconds)):
        time.sleep(max(0.0, start + i / rate - time.perf_counter()))
        yield pairs[i % len(pairs)]


def summary(answers: list[StreamAnswer]) -> str:
    computed = [a.latency_ms for a in answers if a.response is not None]
    dropped = sum(a.dropped for a in answers)
    failed = sum(a.error is not None for a in answers)
    if not computed:
        return f"{len(answers)} frames: 0 answered, {dropped} dropped, {failed} failed"
    p50, p90, p99 = np.percentile(computed, [50, 90, 99])
    return (
        f"{len(answers)} frames: {len(computed)} answered, {dropped} dropped, {failed} failed; "
        f"round trip p50 {p50:.0f} ms, p90 {p90:.0f} ms, p99 {p99:.0f} ms"
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--url", default="http://127.0.0.1:8000")
    p.add_argument("--rate", type=float, default=30.0, help="frames per second (a robot camera: 30)")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--frames", type=Path, default=EXAMPLES, help="a folder of */visual.jpg + tactile.png")
    p.add_argument("--api-key", default=None)
    args = p.parse_args(argv)
    answers: list[StreamAnswer] = []
    second: list[StreamAnswer] = []
    newest = "none yet"
    last_print = time.perf_counter()
    with VitapesClient(args.url, api_key=args.api_key) as client:
        frames = sensor_frames(args.frames, args.rate, args.seconds)
        for answer in client.stream(frames, priority="realtime", timeout_ms=1000, matches=1):
            answers.append(answer)
            second.append(answer)
            if answer.response is not None:  # act on it here
                best = answer.response.results[0].predictions["category"][0]
                newest = f"{best.label} {best.score:.2f}"
            if time.perf_counter() - last_print >= 1.0:
                print(f"{summary(second)}; newest: {newest}", flush=True)
                second, last_print = [], time.perf_counter()
    print(f"all: {summary(answers)} at {args.rate:g} Hz for {args.seconds:g} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
