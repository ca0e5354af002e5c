"""The memory budget's default from the cgroup limit, and its accounting."""

from __future__ import annotations

from pathlib import Path

import pytest

from service.serving.memory_budget import (
    MIN_BUDGET_BYTES,
    NO_CGROUP_BUDGET_BYTES,
    RUNTIME_RESERVE_BYTES,
    MemoryBudget,
    cgroup_memory_limit,
    default_budget,
)
from service.settings import Settings


def test_cgroup_limit_is_read_and_max_means_none(tmp_path: Path) -> None:
    v2, v1 = tmp_path / "memory.max", tmp_path / "memory.limit_in_bytes"
    v2.write_text("2147483648\n")
    assert cgroup_memory_limit((v2, v1)) == 2 * 1024**3
    v2.write_text("max\n")
    assert cgroup_memory_limit((v2, v1)) is None
    v1.write_text("1073741824\n")
    assert cgroup_memory_limit((tmp_path / "absent", v1)) == 1024**3
    v1.write_text("9223372036854771712\n")  # v1's "unlimited"
    assert cgroup_memory_limit((tmp_path / "absent", v1)) is None
    assert cgroup_memory_limit((tmp_path / "absent",)) is None


def test_default_budget_leaves_room_for_the_runtime() -> None:
    assert default_budget(None) == NO_CGROUP_BUDGET_BYTES
    assert default_budget(2 * 1024**3) == 2 * 1024**3 - RUNTIME_RESERVE_BYTES
    assert default_budget(512 * 1024**2) == MIN_BUDGET_BYTES


def test_an_explicit_setting_wins() -> None:
    assert Settings(max_inflight_bytes=12345).inflight_budget() == 12345


def test_charges_fit_or_are_refused_and_release() -> None:
    b = MemoryBudget(100)
    assert b.try_charge(60)
    assert not b.try_charge(50)
    assert b.refused == 1
    assert b.try_charge(40)
    b.release(60)
    assert b.used == 40
    assert b.try_charge(60)
    with pytest.raises(ValueError, match=">= 1"):
        MemoryBudget(0)
