"""The service's own threads, as the operating system sees them: a name and a priority.

Python names its threads for Python only; the kernel sees every one as `python`. Named (`decode_0`,
`infer_0`, `parse_0`), they can be told apart in `top -H`, `ps -L` and /proc/<pid>/task/*/comm,
which is where bench.saturation reads how the CPU is shared between the engine and the rest.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import threading

BACKGROUND_NICENESS = 5
_PR_SET_NAME = 15
_LIBC = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)


def name_os_thread() -> None:
    """Give the calling thread its Python name at the OS level (Linux; at most 15 bytes)."""
    name = threading.current_thread().name.encode("ascii", "replace")[:15]
    with contextlib.suppress(AttributeError, OSError):
        _LIBC.prctl(_PR_SET_NAME, ctypes.c_char_p(name), 0, 0, 0)


def lower_priority() -> None:
    """Name this thread, and run it below the event loop (Linux: per-thread niceness): when cores
    are short, the loop, which answers health probes and admits or refuses requests, goes first.
    For threads that mostly run without the GIL (OpenCV decoding)."""
    name_os_thread()
    with contextlib.suppress(OSError, AttributeError):
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), BACKGROUND_NICENESS)
