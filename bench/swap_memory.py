"""Resident memory across model swaps: does the server hand back what a retired version held?

For each VITAPES_MALLOC_ARENAS value given (interleaved, one server at a time, loopback only) it
serves a model repository holding --bundle as version 1, keeps --clients clients sending /predict
back to back, loads --swaps new versions of it one after another (each a hard-linked copy with its
own version), and reads the server's VmRSS once every old version is retired. Every figure lands
in OUT/swap_memory.json; a table is printed.

    python -m bench.swap_memory --bundle models/vitapes-tag-synth --arenas 0 2 --swaps 12 --out out/swap_memory
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx

from bench.loadtest import wait_ready
from bench.payloads import find_pairs
from service.client import Pair, predict_body

ADMIN_KEY = "swap-memory"


def add_version(repo: Path, bundle: Path, number: int) -> None:
    """repo/<model>/<number>/: `bundle`'s files as hard links, its manifest's version 1.0.<number>."""
    folder = repo / bundle.name / str(number)
    for path in bundle.rglob("*"):
        target = folder / path.relative_to(bundle)
        if path.is_dir():
            target.mkdir(parents=True, exist_ok=True)
        elif path.name != "manifest.json":
            target.parent.mkdir(parents=True, exist_ok=True)
            os.link(path, target)
    manifest = json.loads((bundle / "manifest.json").read_text())
    manifest["version"] = f"1.0.{number}"
    (folder / "manifest.json").write_text(json.dumps(manifest, indent=2))


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError(f"no VmRSS for process {pid}")


def wait_until(check: Any, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if check():
            return True
        time.sleep(0.05)
    return bool(check())


def one_server(args: argparse.Namespace, arenas: int, body: bytes, work: Path) -> dict[str, Any]:
    """One server with VITAPES_MALLOC_ARENAS=`arenas`: its RSS before the first swap and after each."""
    repo = work / "repo"
    model = json.loads((args.bundle / "manifest.json").read_text())["name"]  # the repository serves it by this
    add_version(repo, args.bundle, 1)
    env = {
        **os.environ,
        "VITAPES_HOST": "127.0.0.1",
        "VITAPES_PORT": str(args.port),
        "VITAPES_GRPC_PORT": "0",
        "VITAPES_MODEL_REPOSITORY": str(repo),
        "VITAPES_DEFAULT_MODEL": model,
        "VITAPES_DATA_DIR": str(work / "var"),
        "VITAPES_API_KEY": ADMIN_KEY,
        "VITAPES_MALLOC_ARENAS": str(arenas),
    }
    env.pop("VITAPES_MODEL_DIR", None)
    log = args.out / f"server-arenas{arenas}.log"
    proc = subprocess.Popen([sys.executable, "-m", "service"], env=env, stdout=log.open("wb"), stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{args.port}"
    answers: list[int] = []
    stop = threading.Event()

    def client() -> None:
        with httpx.Client(base_url=url, timeout=60) as http:
            while not stop.is_set():
                r = http.post("/predict", content=body, headers={"content-type": "application/json"})
                answers.append(r.status_code)

    clients = [threading.Thread(target=client, daemon=True) for _ in range(args.clients)]
    try:
        if not wait_ready(url, 180):
            raise SystemExit(f"the server did not become ready; see {log}")
        for t in clients:
            t.start()
        wait_until(lambda: len(answers) >= 2 * args.clients, 120)
        rss = [rss_kib(proc.pid)]
        with httpx.Client(base_url=url, timeout=300, headers={"authorization": f"Bearer {ADMIN_KEY}"}) as admin:
            for number in range(2, args.swaps + 2):
                add_version(repo, args.bundle, number)
                seen = len(answers)
                admin.post(f"/v2/repository/models/{model}/load").raise_for_status()
                wait_until(lambda seen=seen: len(answers) >= seen + args.clients, 120)  # served by the new one
                shutil.rmtree(repo / args.bundle.name / str(number - 1))
                wait_until(lambda: not admin.get("/models").json()["models"][0]["retiring"], 120)
                rss.append(rss_kib(proc.pid))
                print(f"  arenas {arenas}: swap {number - 1}: {rss[-1] / 1024:.0f} MiB", flush=True)
    finally:
        stop.set()
        for t in clients:
            t.join(60)
        proc.terminate()
        proc.wait(60)
    failed = sum(status != 200 for status in answers)
    return {
        "arenas": arenas,
        "rss_mib": [round(kib / 1024, 1) for kib in rss],
        "growth": round(rss[-1] / rss[0], 3),
        "worst": round(max(rss) / rss[0], 3),
        "answers": len(answers),
        "failed": failed,
    }


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m bench.swap_memory", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--bundle", type=Path, default=Path("models/vitapes-tag-synth"))
    p.add_argument("--arenas", type=int, nargs="+", default=[0, 2], help="VITAPES_MALLOC_ARENAS values, in turn")
    p.add_argument("--rounds", type=int, default=1, help="servers per value, interleaved (A B B A for 2)")
    p.add_argument("--swaps", type=int, default=12)
    p.add_argument("--clients", type=int, default=16)
    p.add_argument("--images", type=Path, default=Path("examples"), help="pairs to send (bench.payloads layouts)")
    p.add_argument("--port", type=int, default=18437)
    p.add_argument("--out", type=Path, default=Path("out/swap_memory"))
    args = p.parse_args(argv)
    if not 1 <= args.swaps <= 50 or not 1 <= args.clients <= 64 or not 1 <= args.rounds <= 4:
        p.error("need 1 <= --swaps <= 50, 1 <= --clients <= 64 and 1 <= --rounds <= 4")
    if not (args.bundle / "manifest.json").is_file():
        p.error(f"{args.bundle} is not a bundle (no manifest.json)")
    return args


def order(values: list[int], rounds: int) -> list[int]:
    """Interleaved: forwards, then backwards, and so on (A B, B A, ...)."""
    return [v for r in range(rounds) for v in (values if r % 2 == 0 else values[::-1])]


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    visual, tactile = find_pairs(args.images, limit=1)[0]
    body = predict_body([Pair(visual, tactile)], matches=1)
    runs = []
    for arenas in order(args.arenas, args.rounds):
        with tempfile.TemporaryDirectory(prefix="vitapes-swap-memory-") as work:
            runs.append(one_server(args, arenas, body, Path(work)))
    report = {"bundle": str(args.bundle), "swaps": args.swaps, "clients": args.clients, "runs": runs}
    (args.out / "swap_memory.json").write_text(json.dumps(report, indent=1))
    print(f"{'arenas':>6} {'before MiB':>10} {'after MiB':>9} {'after/before':>12} {'worst':>6} {'failed':>6}")
    for run in runs:
        before, after = run["rss_mib"][0], run["rss_mib"][-1]
        print(f"{run['arenas']:>6} {before:>10} {after:>9} {run['growth']:>12} {run['worst']:>6} {run['failed']:>6}")
    print(f"wrote {args.out / 'swap_memory.json'}")
    return 0 if all(run["failed"] == 0 for run in runs) else 1


if __name__ == "__main__":
    raise SystemExit(main())
