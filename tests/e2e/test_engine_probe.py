"""The engine probe through a real server: auto times the shipped bundle's candidates on this CPU,
serves the winner by the rule, caches the table in the data dir, and a restart reads it."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pytest

from service.client import VitapesClient
from service.engines.probe import CACHE_FILE, LATENCY_SLACK
from tests.helpers import ServerProcess

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]  # two starts, the first timing every engine

SMALL = {"VITAPES_MAX_BATCH_SIZE": "4", "VITAPES_MAX_PAIRS_PER_REQUEST": "4"}  # a shorter probe


def engine_of(server: ServerProcess) -> dict:  # type: ignore[type-arg]
    with VitapesClient(server.url) as client:
        return client.model()["engine"]


def test_auto_measures_serves_the_winner_and_caches_the_table(
    start_server: Callable[..., ServerProcess], tmp_path: Path, real_pair: tuple[bytes, bytes]
) -> None:
    server = start_server(VITAPES_ENGINE_PROBE="auto", **SMALL)
    engine = engine_of(server)
    measured = engine["measured"]
    assert len(measured) >= 2, engine["reason"]  # the shipped bundle verifies several combinations
    assert engine["reason"].startswith("auto, measured")
    best_batch1 = min(m["batch1_ms"] for m in measured)
    eligible = [m for m in measured if m["batch1_ms"] <= LATENCY_SLACK * best_batch1]
    winner = max(eligible, key=lambda m: m["max_batch_pairs_per_s"])
    assert (engine["runtime"], engine["precision"]) == (winner["runtime"], winner["precision"])
    with VitapesClient(server.url) as client:
        assert client.predict(*real_pair).results[0].predictions["category"]
    assert server.stop() == 0
    cache = json.loads((tmp_path / "var" / CACHE_FILE).read_text())["tables"]
    assert len(cache) == 1  # one table per bundle served
    assert cache[0]["key"]["max_batch_size"] == 4
    assert cache[0]["measurements"] == measured

    again = start_server(VITAPES_ENGINE_PROBE="cached", **SMALL)
    assert engine_of(again)["measured"] == measured  # the same figures: read, not measured again
    assert "cached measurements" in again.log()
