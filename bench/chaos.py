"""Fault run: two replicas of the service under valid traffic while everything around them breaks,
all at once, for --duration seconds (not run by CI; loopback only; bounded in time and count).

- replica `file`: the file gallery on a real 4 MiB tmpfs that fills up and is freed again (root);
- replica `pg`: the shared gallery on a real PostgreSQL that is crashed and restarted;
- both: an engine that turns slow (calls of --slow-s, beyond the watchdog once a cycle);
- clients alongside the valid ones: slow-loris uploads, oversize bodies, truncated bodies, bad input.

A legal request may be answered 200, or 503/504/507 (the service shedding load, a deadline, a full
disk); anything else, and any reset or broken answer to a legal request, counts as a failure. Each
replica's RSS is sampled every second; at the end both must be ready. The report (JSON in --out):
status counts per replica and kind, legal-request failures, RSS growth after --warmup, readiness.

    python -m bench.chaos --images examples --duration 600 --out out/chaos
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import json
import os
import random
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections import Counter
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import httpx

from bench.loadtest import wait_ready
from bench.payloads import find_pairs
from bench.peer import free_port
from tests.support.disk import fill  # the full-disk tests' filler

LEGAL_OK = {200, 201, 503, 504, 507}
API_KEY = "chaos-run-key-7d2f9a61c3"


# -- the service with an engine that can turn slow ----------------------------------------------
def serve_with_slow_engine(flag: Path) -> int:
    """`python -m service`, but each engine call first sleeps as long as `flag` says (seconds, a
    float; no file: no delay). Only this bench does this: the service has no such switch."""
    import service.app
    from service.__main__ import main

    real_open = service.app.__dict__["open_engine"]

    def open_slowable(settings: Any, bundle: Any) -> Any:
        engine, choice = real_open(settings, bundle)
        infer = engine.infer

        def slow_infer(inputs: Any) -> Any:
            with contextlib.suppress(OSError, ValueError):
                time.sleep(float(flag.read_text()))
            return infer(inputs)

        engine.infer = slow_infer
        return engine, choice

    service.app.__dict__["open_engine"] = open_slowable
    return main()


class Replica:
    def __init__(self, name: str, env: dict[str, str], work: Path) -> None:
        self.name, self.port = name, free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.flag = work / f"{name}.slow"
        self.log_path = work / f"{name}.log"
        full = {
            **os.environ,
            "VITAPES_PORT": str(self.port),
            "VITAPES_GRPC_PORT": "0",  # two replicas: one default gRPC port
            "VITAPES_API_KEY": API_KEY,
            "VITAPES_BODY_TIMEOUT_S": "5",
            "VITAPES_ENGINE_TIMEOUT_S": "4",
            "VITAPES_REQUEST_TIMEOUT_MS": "8000",
            "VITAPES_ENGINE_PROBE": "off",
            **env,
        }
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "bench.chaos", "serve", str(self.flag)],
            env=full,
            stdout=self.log_path.open("wb"),
            stderr=subprocess.STDOUT,
        )
        if not wait_ready(self.url, 120):
            self.proc.kill()
            raise SystemExit(f"replica {name} did not become ready: see {self.log_path}")

    def rss_mib(self) -> float:
        with contextlib.suppress(OSError):
            for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
        return float("nan")

    def stop(self) -> int:
        self.proc.terminate()
        try:
            return self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return -9


# -- the record -------------------------------------------------------------------------------
class Record:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.counts: Counter[tuple[str, str, str]] = Counter()  # (replica, kind, status)
        self.failures: list[str] = []  # legal requests answered outside LEGAL_OK, or broken
        self.rss: dict[str, list[tuple[float, float]]] = {}
        self.events: list[tuple[float, str]] = []

    def add(self, replica: str, kind: str, status: str, legal: bool) -> None:
        with self.lock:
            self.counts[(replica, kind, status)] += 1
            if legal and not (status.isdigit() and int(status) in LEGAL_OK) and len(self.failures) < 200:
                self.failures.append(f"{replica} {kind}: {status}")

    def event(self, t0: float, what: str) -> None:
        with self.lock:
            self.events.append((round(time.monotonic() - t0, 1), what))


# -- traffic ----------------------------------------------------------------------------------
def legal(replica: Replica, kind: str, record: Record, send: Callable[[], httpx.Response]) -> None:
    try:
        status = str(send().status_code)
    except httpx.HTTPError as exc:  # a reset, a broken answer or a timeout: never acceptable here
        status = type(exc).__name__
    record.add(replica.name, kind, status, legal=True)


def valid_traffic(replica: Replica, pairs: list[tuple[bytes, bytes]], record: Record, stop: threading.Event) -> None:
    auth = {"Authorization": f"Bearer {API_KEY}"}
    with httpx.Client(base_url=replica.url, timeout=30) as client:
        n = 0
        while not stop.is_set():
            n += 1
            v, t = random.choice(pairs)
            files = {"visual": ("v.jpg", v), "tactile": ("t.png", t)}
            legal(replica, "predict", record, partial(client.post, "/predict", files=files))
            if n % 5 == 0:  # a reference write: disk and database faults show here
                ref_id = f"chaos/{replica.name}-{uuid.uuid4().hex[:12]}"  # clients never collide (no 409)
                item = {"id": ref_id, "label": "Rubber", "visual": _b64(v), "tactile": _b64(t)}
                body = {"items": [item]}
                legal(replica, "reference", record, partial(client.post, "/references", json=body, headers=auth))
            if n % 7 == 0:
                legal(replica, "live", record, lambda: client.get("/health/live"))


def hostile_traffic(replica: Replica, pairs: list[tuple[bytes, bytes]], record: Record, stop: threading.Event) -> None:
    """Clients that misbehave; their answers are counted, not judged (the service's must stay legal)."""
    kinds: dict[str, Callable[[], str]] = {
        "slow_loris": lambda: _slow_loris(replica),
        "oversize": lambda: _oversize(replica),
        "truncated": lambda: _truncated(replica, random.choice(pairs)),
        "bad_input": lambda: _bad_input(replica),
    }
    while not stop.is_set():
        kind = random.choice(list(kinds))
        record.add(replica.name, kind, kinds[kind](), legal=False)


def _raw(replica: Replica, head: bytes, body: bytes, pace_s: float = 0.0, close_early: bool = False) -> str:
    """Send by hand; -> the answer's status, or what happened to the connection. A server that
    answers early (408, 413) and closes may cut the upload off: its answer is still read."""
    try:
        with socket.create_connection(("127.0.0.1", replica.port), timeout=15) as s:
            try:
                s.sendall(head)
                step = 64 if pace_s else len(body) or 1
                for i in range(0, len(body), step):
                    s.sendall(body[i : i + step])
                    if pace_s:
                        time.sleep(pace_s)
            except OSError as exc:
                sent_error = type(exc).__name__
            else:
                sent_error = ""
                if close_early:
                    return "closed-by-client"
            answer = s.recv(64)
            if answer.startswith(b"HTTP/1.1 "):
                return answer.split(b" ")[1].decode()
            return sent_error or "no-answer"
    except OSError as exc:
        return type(exc).__name__


def _head(path: str, length: int, ctype: str = "application/json") -> bytes:
    return (
        f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: {ctype}\r\nContent-Length: {length}\r\n\r\n".encode()
    )


def _slow_loris(replica: Replica) -> str:
    body = b'{"pairs": [{"visual": "' + b"A" * 4000
    return _raw(replica, _head("/predict", 100_000), body, pace_s=0.2)  # 64 B every 0.2 s: past the body timeout


def _oversize(replica: Replica) -> str:
    return _raw(replica, _head("/predict", 80 * 1024 * 1024), b"x" * 65536)


def _truncated(replica: Replica, pair: tuple[bytes, bytes]) -> str:
    v, t = pair
    body = json.dumps({"pairs": [{"visual": _b64(v), "tactile": _b64(t)}]}).encode()
    return _raw(replica, _head("/predict", len(body)), body[: len(body) // 2], close_early=True)


def _bad_input(replica: Replica) -> str:
    body = json.dumps({"pairs": [{"visual": "bm90IGFuIGltYWdl", "tactile": "bm90IGFuIGltYWdl"}]}).encode()
    return _raw(replica, _head("/predict", len(body)), body)


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


# -- the faults -------------------------------------------------------------------------------
def faults(
    replicas: list[Replica], pg: Any, disk: Path, record: Record, stop: threading.Event, t0: float, slow_s: float
) -> None:
    """One cycle a minute: the engine slow for 10 s (one call beyond the watchdog), the disk full for
    15 s, PostgreSQL crashed for 10 s; then quiet."""
    while not stop.wait(5):
        for r in replicas:
            r.flag.write_text(str(slow_s))
        record.event(t0, f"engine slow ({slow_s} s a call)")
        stop.wait(10)
        for r in replicas:
            r.flag.write_text("5")  # past VITAPES_ENGINE_TIMEOUT_S=4: the watchdog fails that batch
        stop.wait(6)
        for r in replicas:
            r.flag.unlink(missing_ok=True)
        record.event(t0, "engine normal")
        filler = fill(disk)
        record.event(t0, "disk full")
        stop.wait(15)
        filler.unlink()
        record.event(t0, "disk freed")
        pg.stop("immediate")
        record.event(t0, "postgresql crashed")
        stop.wait(10)
        pg.start()
        record.event(t0, "postgresql restarted")
        stop.wait(10)


def sample_rss(replicas: list[Replica], record: Record, stop: threading.Event, t0: float) -> None:
    while not stop.wait(1):
        for r in replicas:
            record.rss.setdefault(r.name, []).append((round(time.monotonic() - t0, 1), r.rss_mib()))


# -- the run ----------------------------------------------------------------------------------
def run(args: argparse.Namespace) -> dict[str, Any]:
    from tests.support.postgres import PostgresServer  # the tests' throw-away server: initdb, crash, restart

    pairs = find_pairs(Path(args.images), limit=16)
    work = Path(tempfile.mkdtemp(prefix="vitapes-chaos-"))
    disk = work / "disk"
    disk.mkdir()
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(disk)], capture_output=True, check=False
    )
    if mounted.returncode != 0:
        raise SystemExit(f"a tmpfs for the full-disk fault needs root: {mounted.stderr.decode().strip()}")
    pg = PostgresServer()
    pg.start()
    replicas: list[Replica] = []
    record, stop = Record(), threading.Event()
    try:
        replicas = [
            Replica("file", {"VITAPES_DATA_DIR": str(disk)}, work),
            Replica("pg", {"VITAPES_DATA_DIR": str(work / "pg-data"), "VITAPES_GALLERY_URL": pg.url}, work),
        ]
        t0 = time.monotonic()
        threads = [threading.Thread(target=sample_rss, args=(replicas, record, stop, t0))]
        threads.append(threading.Thread(target=faults, args=(replicas, pg, disk, record, stop, t0, args.slow_s)))
        for r in replicas:
            threads += [
                threading.Thread(target=valid_traffic, args=(r, pairs, record, stop)) for _ in range(args.clients)
            ]
            threads += [threading.Thread(target=hostile_traffic, args=(r, pairs, record, stop)) for _ in range(2)]
        for th in threads:
            th.start()
        stop.wait(args.duration)
        stop.set()
        for th in threads:
            th.join(timeout=90)
        for r in replicas:
            r.flag.unlink(missing_ok=True)
        if not pg.running():
            pg.start()
        ready = {r.name: _ready_within(r, 30) for r in replicas}
        report = summarise(record, args, ready)
        # The service logs what went wrong on its side; a traceback there is a bug, whatever the clients saw.
        report["tracebacks_in_log"] = {
            r.name: r.log_path.read_text(errors="replace").count("Traceback") for r in replicas
        }
        return report
    finally:
        for r in replicas:
            r.stop()
        pg.close()
        subprocess.run(["umount", "-l", str(disk)], check=False)


def _ready_within(replica: Replica, seconds: float) -> bool:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        with contextlib.suppress(httpx.HTTPError):
            if httpx.get(f"{replica.url}/health/ready", timeout=2).status_code == 200:
                return True
        time.sleep(0.5)
    return False


def summarise(record: Record, args: argparse.Namespace, ready: dict[str, bool]) -> dict[str, Any]:
    counts: dict[str, dict[str, dict[str, int]]] = {}
    for (replica, kind, status), n in sorted(record.counts.items()):
        counts.setdefault(replica, {}).setdefault(kind, {})[status] = n
    rss = {}
    for name, samples in record.rss.items():
        after = [m for t, m in samples if t >= args.warmup]
        rss[name] = {
            "at_warmup_mib": round(after[0], 1) if after else None,
            "max_mib": round(max(after), 1) if after else None,
            "end_mib": round(after[-1], 1) if after else None,
            "growth_after_warmup_mib": round(after[-1] - after[0], 1) if after else None,
            "each_minute_mib": [round(m, 1) for m in [s[1] for s in samples][::60]],
        }
    return {
        "duration_s": args.duration,
        "clients_per_replica": args.clients,
        "legal_failures": len(record.failures),
        "legal_failure_examples": record.failures[:20],
        "ready_at_end": ready,
        "rss": rss,
        "counts": counts,
        "faults": record.events,
    }


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["serve"]:  # a replica: the service with the slow-engine switch at argv[1]
        return serve_with_slow_engine(Path(argv[1]))
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--images", default="examples", help="folder of image pairs (Touch-and-Go layout or examples/)")
    p.add_argument("--duration", type=float, default=600.0, help="seconds of traffic and faults")
    p.add_argument("--warmup", type=float, default=60.0, help="RSS growth is measured from this second on")
    p.add_argument("--clients", type=int, default=3, help="valid clients per replica")
    p.add_argument("--slow-s", type=float, default=1.0, help="extra seconds per engine call while slow")
    p.add_argument("--out", default="out/chaos")
    args = p.parse_args(argv)
    report = run(args)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "chaos.json").write_text(json.dumps(report, indent=2))
    print(json.dumps({k: v for k, v in report.items() if k != "counts"}, indent=2))
    ok = not report["legal_failures"] and all(report["ready_at_end"].values())
    ok = ok and not any(report["tracebacks_in_log"].values())
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
