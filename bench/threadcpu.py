"""How a loopback server's CPU time is shared between its threads, from /proc (Linux only).

The service names its threads at the OS level (service/serving/threads.py): `infer_N` (the engine call),
`decode_N`, `parse_N`; the main thread runs the event loop; the rest, unnamed, are the runtime's
own worker threads (OpenVINO's or ONNX Runtime's pool), counted with the engine.

    python -m bench.threadcpu --port 8000 --seconds 10
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections import Counter
from pathlib import Path

GROUPS = (("infer", "engine"), ("decode", "decode"), ("parse", "parse"))


def listening_pid(port: int) -> int | None:
    """The pid of the process listening on TCP `port` (IPv4 or IPv6), or None."""
    inodes = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            if fields[3] == "0A" and int(fields[1].rsplit(":", 1)[1], 16) == port:  # 0A: LISTEN
                inodes.add(fields[9])
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            for fd in os.listdir(f"/proc/{pid}/fd"):
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
                if target.startswith("socket:[") and target[8:-1] in inodes:
                    return int(pid)
        except OSError:
            continue
    return None


def _ticks(pid: int) -> dict[int, tuple[str, int]]:
    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            stat = Path(f"/proc/{pid}/task/{tid}/stat").read_text()
        except OSError:
            continue
        name = stat[stat.index("(") + 1 : stat.rindex(")")]
        fields = stat[stat.rindex(")") + 2 :].split()
        out[int(tid)] = (name, int(fields[11]) + int(fields[12]))  # utime + stime
    return out


def group_of(pid: int, tid: int, name: str) -> str:
    if tid == pid:
        return "event loop"
    for prefix, group in GROUPS:
        if name.startswith(prefix):
            return group
    return "engine"  # the runtime's own unnamed worker threads


def measure(pid: int, seconds: float) -> dict[str, float]:
    """Per group, the share of one core used over `seconds` (100 = one core busy)."""
    before = _ticks(pid)
    time.sleep(seconds)
    after = _ticks(pid)
    hz = os.sysconf("SC_CLK_TCK")
    used: Counter[str] = Counter()
    for tid, (name, ticks) in after.items():
        used[group_of(pid, tid, name)] += ticks - before.get(tid, (name, 0))[1]
    shares = {group: round(100 * t / hz / seconds, 1) for group, t in sorted(used.items())}
    shares["total"] = round(sum(v for k, v in shares.items()), 1)
    return shares


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m bench.threadcpu", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--seconds", type=float, default=10.0)
    args = p.parse_args(argv)
    pid = listening_pid(args.port)
    if pid is None:
        p.error(f"no process of this user listens on port {args.port}")
    sys.stdout.write(json.dumps({"pid": pid, "core_percent": measure(pid, args.seconds)}) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
