"""A health prober in its own process, as a kubelet is: `python -m tests.probe PORT PATH PERIOD_S`.

It GETs PATH on 127.0.0.1:PORT on a fresh connection every PERIOD_S with a minimal client, until its
stdin closes (or 300 s pass), then prints the latencies in ms as JSON (a failed probe counts as
10000). Its own process, so a busy test process cannot delay it.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import sys
import threading
import time

FAILED_MS = 10_000.0


def probe(port: int, path: str, timeout_s: float = 10.0) -> bool:
    """One GET on a fresh connection; True on a 200."""
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=timeout_s) as s:
            s.sendall(f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n".encode())
            answer = b""
            while chunk := s.recv(4096):
                answer += chunk
    except OSError:
        return False
    return answer.startswith(b"HTTP/1.1 200 ")


def main(port: int, path: str, period_s: float) -> None:
    # Ahead of the test's own load generators on these shared cores, where permitted: what is
    # measured is the server's answer, not how long this process waited for a core.
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, 0, -5)
    stop = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
    latencies: list[float] = []
    end = time.monotonic() + 300
    while not stop.is_set() and time.monotonic() < end:
        started = time.monotonic()
        ok = probe(port, path)
        latencies.append((time.monotonic() - started) * 1000 if ok else FAILED_MS)
        stop.wait(period_s)
    sys.stdout.write(json.dumps(latencies))


if __name__ == "__main__":
    main(int(sys.argv[1]), sys.argv[2], float(sys.argv[3]))
