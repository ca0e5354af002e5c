"""The memory budget for request bodies in flight: admission before a body is read.

A request is charged BODY_MEMORY_FACTOR x its Content-Length when its headers arrive, and refused
at once (503) if that does not fit; a body without a length is charged chunk by chunk as it
streams. The charge is released when the response has been sent. So many large uploads at once
cost at most the budget, instead of every body, its parsed JSON, its decoded bytes and its pixels
at the same time.
"""

from __future__ import annotations

import logging
from pathlib import Path

logger = logging.getLogger(__name__)

# Peak bytes of memory per body byte while a JSON request is parsed and decoded: the body, its
# base64 strings, the decoded image bytes and the decoded pixels overlap (the measured factor is in
# docs/api.md, "Memory budget"; this rounds it up).
BODY_MEMORY_FACTOR = 3
# What the process needs besides request bodies: the model, ONNX Runtime's arenas at the largest
# batch, Python and the libraries, with room to spare over a warmed-up idle server's RSS.
RUNTIME_RESERVE_BYTES = 768 * 1024 * 1024
MIN_BUDGET_BYTES = 128 * 1024 * 1024
NO_CGROUP_BUDGET_BYTES = 512 * 1024 * 1024
CGROUP_LIMIT_FILES = (
    Path("/sys/fs/cgroup/memory.max"),  # cgroup v2
    Path("/sys/fs/cgroup/memory/memory.limit_in_bytes"),
)  # cgroup v1
NO_LIMIT_ABOVE = 1 << 60  # cgroup v1 writes "no limit" as a number near 2**63


def cgroup_memory_limit(paths: tuple[Path, ...] = CGROUP_LIMIT_FILES) -> int | None:
    """The cgroup memory limit in bytes (v2, else v1), or None when there is none."""
    for path in paths:
        try:
            text = path.read_text().strip()
        except OSError:
            continue
        return int(text) if text.isdigit() and int(text) < NO_LIMIT_ABOVE else None
    return None


def default_budget(limit: int | None) -> int:
    """Bytes for request bodies in flight: the cgroup limit less the runtime's own needs."""
    if limit is None:
        return NO_CGROUP_BUDGET_BYTES
    return max(MIN_BUDGET_BYTES, limit - RUNTIME_RESERVE_BYTES)


class MemoryBudget:
    """Bytes charged by requests in flight, against a fixed total. Used on the event loop only."""

    def __init__(self, total: int) -> None:
        if total < 1:
            raise ValueError("the memory budget must be >= 1 byte")
        self.total = total
        self.used = 0
        self.refused = 0  # requests refused for lack of room

    def try_charge(self, nbytes: int) -> bool:
        if self.used + nbytes > self.total:
            self.refused += 1
            return False
        self.used += nbytes
        return True

    def release(self, nbytes: int) -> None:
        self.used -= nbytes
