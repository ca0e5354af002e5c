"""OS-level thread names (service/serving/threads.py) and the per-thread CPU reading that relies on them."""

from __future__ import annotations

import os
import socket
import threading
from pathlib import Path

from bench import threadcpu
from service.serving.threads import name_os_thread


def test_a_named_thread_shows_its_name_to_the_os_and_its_cpu_is_grouped() -> None:
    seen: dict[str, str] = {}
    named, stop = threading.Event(), threading.Event()

    def work() -> None:
        name_os_thread()
        seen["comm"] = Path(f"/proc/self/task/{threading.get_native_id()}/comm").read_text().strip()
        named.set()
        # Spin until told to stop, not for a fixed time: reading /proc for every thread of a
        # test process that holds many runtime pools can outlast any fixed spin under the GIL.
        while not stop.is_set():
            pass

    thread = threading.Thread(target=work, name="decode_7")
    thread.start()
    try:
        assert named.wait(10)
        shares = threadcpu.measure(os.getpid(), 0.6)
    finally:
        stop.set()
        thread.join()
    assert seen["comm"] == "decode_7"
    assert shares["decode"] > 40  # one thread spinning for the whole window: most of one core
    assert shares["total"] >= shares["decode"]


def test_the_listening_process_is_found_by_its_port() -> None:
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        assert threadcpu.listening_pid(server.getsockname()[1]) == os.getpid()
    with socket.socket() as unused:
        unused.bind(("127.0.0.1", 0))
        free_port = unused.getsockname()[1]
    assert threadcpu.listening_pid(free_port) is None


def test_groups() -> None:
    assert threadcpu.group_of(10, 10, "python") == "event loop"
    assert threadcpu.group_of(10, 11, "infer_0") == "engine"
    assert threadcpu.group_of(10, 12, "python") == "engine"  # the runtime's own pool
    assert threadcpu.group_of(10, 13, "parse_0") == "parse"
