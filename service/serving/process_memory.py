"""The process's malloc: how many arenas it may keep, and handing freed memory back to the system.

glibc gives each thread that allocates concurrently an arena of its own, up to 8 a core, and keeps
what is freed in them. A server that loads and frees model versions from worker threads then grows
with every swap: on a 2-core Zen 3, ten swaps of the default bundle under 16 clients took the RSS
1.34x and 1.35x up with glibc's default, and 0.86x and 0.95x (1.04x at worst) with two arenas
(`python -m bench.swap_memory`, docs/api.md). Both calls are no-ops where the C library is not
glibc (musl, macOS)."""

from __future__ import annotations

import contextlib
import ctypes
import gc

M_ARENA_MAX = -8  # glibc's <malloc.h>


def _glibc() -> ctypes.CDLL | None:
    with contextlib.suppress(OSError):
        libc = ctypes.CDLL("libc.so.6")
        if hasattr(libc, "mallopt") and hasattr(libc, "malloc_trim"):
            return libc
    return None


def limit_arenas(arenas: int) -> bool:
    """Allow at most `arenas` malloc arenas (0: glibc's default) -> whether the limit was set.

    Call it before the server starts its threads: arenas already made stay."""
    libc = _glibc()
    if arenas <= 0 or libc is None:
        return False
    return bool(libc.mallopt(M_ARENA_MAX, arenas))


def hand_back() -> None:
    """Free what a retired model version left (reference cycles too), and return the freed pages
    of every arena to the system."""
    gc.collect()
    libc = _glibc()
    if libc is not None:
        libc.malloc_trim(0)
