"""The malloc arena limit the server sets as it starts (VITAPES_MALLOC_ARENAS): glibc's own report
(`malloc_info`) counts the arenas of a fresh process whose threads each allocate, with and without
the limit. A fresh process each time: a limit holds for the arenas made after it."""

from __future__ import annotations

import platform
import subprocess
import sys

import pytest

from service.serving.process_memory import hand_back, limit_arenas
from tests.helpers import ROOT

pytestmark = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="malloc arenas are glibc's")

# Six threads allocate and stay alive while glibc describes its heaps: one <heap> per arena.
ARENAS_SEEN = """
import ctypes, os, sys, tempfile, threading
from service.serving.process_memory import limit_arenas
limit_arenas(int(sys.argv[1]))
barrier, kept = threading.Barrier(7), []
def allocate():
    kept.append(bytearray(200_000))
    barrier.wait()
    barrier.wait()
threads = [threading.Thread(target=allocate) for _ in range(6)]
for t in threads:
    t.start()
barrier.wait()
libc = ctypes.CDLL("libc.so.6")
libc.fopen.restype = ctypes.c_void_p
fd, path = tempfile.mkstemp()
os.close(fd)
stream = ctypes.c_void_p(libc.fopen(path.encode(), b"w"))
libc.malloc_info(0, stream)
libc.fclose(stream)
print(open(path).read().count("<heap nr="))
os.unlink(path)
barrier.wait()
"""


def arenas_seen(limit: int) -> int:
    done = subprocess.run(
        [sys.executable, "-c", ARENAS_SEEN, str(limit)], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    return int(done.stdout)


def test_the_limit_bounds_the_arenas_threads_make() -> None:
    assert arenas_seen(2) == 2
    assert arenas_seen(1) == 1


def test_without_a_limit_each_thread_gets_its_own() -> None:
    # glibc's default allows 8 a core: the main arena and one per thread on any machine with a core
    assert arenas_seen(0) == 7


def test_zero_leaves_glibc_alone_and_hand_back_is_safe_to_call() -> None:
    assert limit_arenas(0) is False
    hand_back()
