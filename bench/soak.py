"""Soak test: mixed and hostile traffic against a ViTaPEs server for a long while (not run by CI).

Starts `python -m service` itself (--serve, loopback only) or loads a running one (--url with
--pid for its memory). For --duration seconds it sends, from --workers threads, a mix of:
valid pairs (JSON and multipart), the bad-input corpus (invalid base64, not an image, truncated
JPEG, GIF, bad JSON, wrong content type, too many pairs), oversize bodies (over the body limit,
and legal 10 MB images), clients that disconnect mid-body or before their answer; and every
--burst-every seconds an overload burst of --burst-clients at once. It samples the server's RSS
every second and reports RSS over time, status counts per kind, latency percentiles, RSS growth
after warm-up, statuses outside 200/4xx/503/504, and readiness at the end (JSON in --out).

    python -m bench.soak --serve --images data/eval_gelsight --duration 600 --out out/soak
"""

from __future__ import annotations

import argparse
import base64
import json
import logging
import os
import random
import socket
import subprocess
import sys
import threading
import time
from collections import Counter, defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import cv2
import httpx
import numpy as np

from bench.loadtest import is_loopback, wait_ready
from bench.payloads import find_pairs

logger = logging.getLogger(__name__)
ACCEPTED = {200, 503, 504}  # and every 4xx


@dataclass
class Corpus:
    """Request bodies by kind, built once from real image files."""

    valid: list[bytes]
    multipart: list[tuple[bytes, bytes]]
    bad: list[tuple[str, bytes]]  # (content type, body)
    large: bytes  # a legal body of two ~9.7 MB PNGs
    pairs_over_limit: bytes


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def build_corpus(pairs: list[tuple[bytes, bytes]]) -> Corpus:
    v, t = pairs[0]
    gif = (
        b"GIF89a\x01\x00\x01\x00\x80\x00\x00\x00\x00\x00\xff\xff\xff!\xf9\x04\x01\x00\x00\x00\x00,\x00\x00"
        b"\x00\x00\x01\x00\x01\x00\x00\x02\x02D\x01\x00;"
    )

    def body(visual: str, tactile: str, n: int = 1) -> bytes:
        return json.dumps({"pairs": [{"visual": visual, "tactile": tactile}] * n}).encode()

    tactile = cv2.imdecode(np.frombuffer(t, np.uint8), cv2.IMREAD_COLOR)
    if tactile is None:
        raise SystemExit("the first tactile file is not a decodable image")
    big = cv2.imencode(".png", cv2.resize(tactile, (1920, 1680)), [cv2.IMWRITE_PNG_COMPRESSION, 0])[1].tobytes()
    bad = [
        ("application/json", body("not base64!", b64(t))),
        ("application/json", body(b64(b"plain text, not an image" * 10), b64(t))),
        ("application/json", body(b64(v[: len(v) // 2]), b64(t))),  # truncated JPEG
        ("application/json", body(b64(gif), b64(t))),
        ("application/json", b'{"pairs": [{"visual": '),
        ("application/json", b'{"pairs": []}'),
        ("text/plain", b"hello"),
        ("application/json", json.dumps({"pairs": [{"visual": b64(v)}]}).encode()),
    ]
    return Corpus(
        valid=[body(b64(a), b64(b)) for a, b in pairs],
        multipart=pairs,
        bad=bad,
        large=json.dumps({"pairs": [{"visual": b64(big), "tactile": b64(big)}] * 2}).encode(),
        pairs_over_limit=body(b64(v), b64(t), n=9),
    )


@dataclass
class Record:
    lock: threading.Lock = field(default_factory=threading.Lock)
    statuses: dict[str, Counter[str]] = field(default_factory=lambda: defaultdict(Counter))
    latencies: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    rss: list[tuple[float, int]] = field(default_factory=list)  # (s since start, bytes)

    def add(self, kind: str, status: str, latency_ms: float) -> None:
        with self.lock:
            self.statuses[kind][status] += 1
            self.latencies[kind].append(latency_ms)


class Traffic:
    """One kind of request per method; each returns a status (a number, or what went wrong)."""

    def __init__(self, url: str, corpus: Corpus, client: httpx.Client) -> None:
        self.url, self.corpus, self.client = url, corpus, client
        parsed = urlparse(url)
        self.host, self.port = parsed.hostname or "127.0.0.1", parsed.port or 80

    def valid(self) -> str:
        body = random.choice(self.corpus.valid)
        return self._post(body, "application/json")

    def multipart(self) -> str:
        v, t = random.choice(self.corpus.multipart)
        try:
            r = self.client.post(f"{self.url}/predict", files={"visual": ("v.jpg", v), "tactile": ("t.jpg", t)})
        except httpx.HTTPError as exc:
            return type(exc).__name__
        return str(r.status_code)

    def bad(self) -> str:
        ctype, body = random.choice(self.corpus.bad)
        return self._post(body, ctype)

    def oversize(self) -> str:
        choice = random.random()
        if choice < 0.4:  # over the body limit: refused from Content-Length
            return self._raw(
                b"POST /predict HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                b"Content-Length: 999999999\r\n\r\n",
                read=True,
            )
        if choice < 0.6:
            return self._post(self.corpus.pairs_over_limit, "application/json")
        return self._post(self.corpus.large, "application/json")

    def disconnect(self) -> str:
        body = random.choice(self.corpus.valid)
        head = (
            b"POST /predict HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            + f"Content-Length: {len(body)}\r\n\r\n".encode()
        )
        if random.random() < 0.5:
            return self._raw(head + body[: len(body) // 2], read=False)  # mid-body
        return self._raw(head + body, read=False)  # before the answer

    def _post(self, body: bytes, ctype: str) -> str:
        try:
            r = self.client.post(f"{self.url}/predict", content=body, headers={"content-type": ctype})
        except httpx.HTTPError as exc:
            return type(exc).__name__
        return str(r.status_code)

    def _raw(self, data: bytes, read: bool) -> str:
        try:
            with socket.create_connection((self.host, self.port), timeout=30) as s:
                s.sendall(data)
                if not read:
                    return "hung up"
                line = s.recv(64).split(b"\r\n", 1)[0].split()
                return line[1].decode() if len(line) > 1 else "no answer"
        except OSError as exc:
            return type(exc).__name__


MIX: list[tuple[str, float]] = [
    ("valid", 0.55),
    ("multipart", 0.1),
    ("bad", 0.2),
    ("oversize", 0.05),
    ("disconnect", 0.1),
]


def worker(traffic: Traffic, record: Record, stop: threading.Event) -> None:
    kinds, weights = zip(*MIX, strict=True)
    while not stop.is_set():
        kind = random.choices(kinds, weights)[0]
        started = time.monotonic()
        status = getattr(traffic, kind)()
        record.add(kind, status, (time.monotonic() - started) * 1000)


def bursts(traffic: Traffic, record: Record, stop: threading.Event, every_s: float, clients: int) -> None:
    while not stop.wait(every_s):
        threads = [threading.Thread(target=lambda: record.add("burst", traffic.valid(), 0.0)) for _ in range(clients)]
        for th in threads:
            th.start()
        for th in threads:
            th.join(120)


def sample_rss(pid: int, record: Record, stop: threading.Event, t0: float) -> None:
    while not stop.wait(1.0):
        with open(f"/proc/{pid}/status") as f:
            kib = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
        record.rss.append((round(time.monotonic() - t0, 1), kib * 1024))


def pct(values: list[float], q: float) -> float:
    return round(float(np.percentile(values, q)), 1) if values else 0.0


def summarise(record: Record, duration: float, warmup_s: float, ready: bool) -> dict[str, Any]:
    after = [b for t, b in record.rss if t >= warmup_s]
    base = float(np.median(after[: max(1, len(after) // 10)])) if after else 0.0
    end = float(np.median(after[-max(1, len(after) // 10) :])) if after else 0.0
    unexpected = {
        kind: {s: n for s, n in c.items() if s.isdigit() and not (int(s) in ACCEPTED or 400 <= int(s) < 500)}
        for kind, c in record.statuses.items()
    }
    return {
        "duration_s": duration,
        "warmup_s": warmup_s,
        "ready_at_end": ready,
        "statuses": {k: dict(c) for k, c in record.statuses.items()},
        "unexpected_statuses": {k: v for k, v in unexpected.items() if v},
        "latency_ms": {
            k: {"p50": pct(v, 50), "p90": pct(v, 90), "p99": pct(v, 99), "n": len(v)}
            for k, v in record.latencies.items()
            if k != "burst"
        },
        "rss_after_warmup_mib": round(base / 2**20, 1),
        "rss_end_mib": round(end / 2**20, 1),
        "rss_growth_pct": round((end - base) / base * 100, 2) if base else None,
        "rss_peak_mib": round(max((b for _, b in record.rss), default=0) / 2**20, 1),
        "rss_over_time": record.rss,
    }


def start_server(args: argparse.Namespace) -> tuple[subprocess.Popen[bytes], str]:
    port = args.port
    env = {**os.environ, "VITAPES_HOST": "127.0.0.1", "VITAPES_PORT": str(port), "VITAPES_GRPC_PORT": "0"}
    log = Path(args.out) / "server.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    proc = subprocess.Popen([sys.executable, "-m", "service"], env=env, stdout=log.open("wb"), stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    if wait_ready(url, 120):
        return proc, url
    proc.terminate()
    raise SystemExit(f"the server did not become ready; see {log}")


def run(args: argparse.Namespace, url: str, pid: int) -> dict[str, Any]:
    corpus = build_corpus(find_pairs(Path(args.images), limit=16))
    record, stop = Record(), threading.Event()
    t0 = time.monotonic()
    with httpx.Client(timeout=60) as client:
        traffic = Traffic(url, corpus, client)
        threads: list[tuple[Callable[..., None], tuple[Any, ...]]] = [
            *((worker, (traffic, record, stop)) for _ in range(args.workers)),
            (bursts, (traffic, record, stop, args.burst_every, args.burst_clients)),
            (sample_rss, (pid, record, stop, t0)),
        ]
        running = [threading.Thread(target=fn, args=a, daemon=True) for fn, a in threads]
        for th in running:
            th.start()
        stop.wait(args.duration)
        stop.set()
        for th in running:
            th.join(180)
        time.sleep(1.0)
        ready = httpx.get(f"{url}/health/ready", timeout=10).status_code == 200
    return summarise(record, args.duration, args.warmup, ready)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m bench.soak", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--serve", action="store_true", help="start `python -m service` (VITAPES_* from the environment)")
    p.add_argument("--port", type=int, default=8765, help="port for --serve")
    p.add_argument("--url", default="http://127.0.0.1:8000", help="a running server (without --serve)")
    p.add_argument("--pid", type=int, default=0, help="its process id, for RSS (without --serve)")
    p.add_argument("--images", default="data/eval_gelsight", help="Touch-and-Go style folder of image files")
    p.add_argument("--duration", type=float, default=600.0, help="seconds of traffic")
    p.add_argument("--warmup", type=float, default=60.0, help="RSS growth is measured from this second on")
    p.add_argument("--workers", type=int, default=4)
    p.add_argument("--burst-every", type=float, default=30.0)
    p.add_argument("--burst-clients", type=int, default=96)
    p.add_argument("--out", default="out/soak")
    args = p.parse_args(argv)
    if not args.serve and (not is_loopback(args.url) or args.pid <= 0):
        p.error("without --serve give --url of a loopback server and its --pid")
    if not 0 < args.duration <= 7200 or not 0 <= args.warmup < args.duration:
        p.error("need 0 < --duration <= 7200 and 0 <= --warmup < --duration")
    return args


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)
    args = parse_args(argv)
    proc, url, pid = None, args.url, args.pid
    if args.serve:
        proc, url = start_server(args)
        pid = proc.pid
    try:
        report = run(args, url, pid)
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(60)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "soak.json").write_text(json.dumps(report, indent=1))
    print(
        f"{args.duration:g} s: RSS after warm-up {report['rss_after_warmup_mib']} MiB, at the end "
        f"{report['rss_end_mib']} MiB ({report['rss_growth_pct']}%), peak {report['rss_peak_mib']} MiB; "
        f"ready at the end: {report['ready_at_end']}; unexpected statuses: {report['unexpected_statuses'] or 'none'}"
    )
    for kind, counts in report["statuses"].items():
        lat = report["latency_ms"].get(kind, {})
        print(f"  {kind:10} {dict(counts)}  p50 {lat.get('p50', '-')} ms  p99 {lat.get('p99', '-')} ms")
    print(f"wrote {out / 'soak.json'}")
    ok = report["ready_at_end"] and not report["unexpected_statuses"]
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
