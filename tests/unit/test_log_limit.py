"""The log filter that summarises a storm of alike messages."""

from __future__ import annotations

import logging

import pytest

from service.serving import log_limit
from service.serving.log_limit import RateLimitFilter


def record(msg: str, *args: object, name: str = "x") -> logging.LogRecord:
    return logging.LogRecord(name, logging.WARNING, __file__, 1, msg, args, None)


def test_a_storm_passes_a_burst_then_one_summary_per_window(monkeypatch: pytest.MonkeyPatch) -> None:
    now = [100.0]
    monkeypatch.setattr(log_limit.time, "monotonic", lambda: now[0])
    f = RateLimitFilter(burst=3, window_s=10)
    passed = [f.filter(record("bad request from %s", i)) for i in range(50)]
    assert passed.count(True) == 3
    assert f.filter(record("another kind")) is True  # other messages are not held back
    now[0] += 10
    summary = record("bad request from %s", 99)
    assert f.filter(summary) is True
    assert summary.getMessage() == "bad request from 99 [47 more like this in the previous 10 s]"


def test_the_table_of_kinds_stays_bounded() -> None:
    f = RateLimitFilter(burst=1, window_s=10, max_kinds=8)
    for i in range(100):
        assert f.filter(record(f"unique {i}"))
    assert len(f._kinds) <= 8
