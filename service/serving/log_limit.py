"""A logging filter that keeps a storm of alike messages from flooding the log.

Records are alike when they come from the same logger, at the same level, with the same message
template (say uvicorn's "Invalid HTTP request received." for every malformed request of a
flood). Each kind passes at most `burst` times per `window_s`; the first one after a window that
dropped some says how many were dropped.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass


@dataclass
class _Kind:
    window_start: float
    passed: int = 0
    dropped: int = 0


class RateLimitFilter(logging.Filter):
    def __init__(
        self, burst: int = 5, window_s: float = 10.0, max_kinds: int = 1024, bursts: dict[str, int] | None = None
    ) -> None:
        """`bursts`: a larger (or smaller) allowance for the records of some loggers, by name."""
        super().__init__()
        self.burst, self.window_s, self.max_kinds = burst, window_s, max_kinds
        self.bursts = bursts or {}
        self._kinds: dict[tuple[str, int, str], _Kind] = {}
        self._lock = threading.Lock()

    def filter(self, record: logging.LogRecord) -> bool:
        key = (record.name, record.levelno, str(record.msg))
        now = time.monotonic()
        with self._lock:
            kind = self._kinds.get(key)
            if kind is None or now - kind.window_start >= self.window_s:
                dropped = kind.dropped if kind else 0
                if len(self._kinds) >= self.max_kinds:
                    self._kinds.clear()  # bounded memory even if every message differs
                self._kinds[key] = kind = _Kind(now)
                if dropped:
                    record.msg = f"{record.getMessage()} [{dropped} more like this in the previous {self.window_s:g} s]"
                    record.args = None
            if kind.passed >= self.bursts.get(record.name, self.burst):
                kind.dropped += 1
                return False
            kind.passed += 1
            return True
