"""A short sweep of the load-test script against a real server; the report's fields are checked."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from bench import loadtest
from tests.helpers import ServerProcess


def test_short_sweep_writes_a_complete_report(shared_server: ServerProcess, tmp_path: Path) -> None:
    out = tmp_path / "load"  # no --images: the pairs of examples/
    rc = loadtest.main(
        [
            "--url",
            shared_server.url,
            "--concurrency",
            "1,4",
            "--rates",
            "4",
            "--duration",
            "2",
            "--warmup",
            "0.5",
            "--pause",
            "0",
            "--out",
            str(out),
            "--quiet",
        ]
    )
    assert rc == 0
    report = json.loads((out / "loadtest.json").read_text())
    levels = report["levels"]
    assert [(lv["mode"], lv["target"]) for lv in levels] == [("closed", 1.0), ("closed", 4.0), ("open", 4.0)]
    for lv in levels:
        assert lv["ok"] > 0
        assert lv["pairs_per_s"] > 0
        assert lv["requests_per_s"] > 0
        lat = lv["latency_ms"]
        assert 0 < lat["p50"] <= lat["p90"] <= lat["p95"] <= lat["p99"]
        assert lv["errors"] == {}, lv["errors"]  # a light sweep: every request answered 200
        assert lv["server"]["inference_ms_p50"] > 0
        assert "latency" in lv["server"]["stats"]
    assert report["model"]["name"]
    rows = list(csv.DictReader((out / "loadtest.csv").open()))
    assert len(rows) == 3
    assert float(rows[0]["pairs_per_s"]) > 0
    png = (out / "loadtest.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


def test_examples_are_the_default_pairs() -> None:
    from bench.payloads import EXAMPLES, find_pairs

    assert loadtest.parse_args([]).images is None
    pairs = find_pairs(EXAMPLES)
    assert len(pairs) == len(list(EXAMPLES.glob("*/visual.jpg"))) >= 4
    assert all(v[:3] == b"\xff\xd8\xff" and t[:8] == b"\x89PNG\r\n\x1a\n" for v, t in pairs)


def test_refuses_a_remote_target() -> None:
    with pytest.raises(SystemExit):
        loadtest.parse_args(["--url", "http://192.0.2.10:8000"])
    assert loadtest.parse_args(["--url", "http://192.0.2.10:8000", "--allow-remote"]).allow_remote
    assert loadtest.is_loopback("http://127.0.0.1:8000")
    assert loadtest.is_loopback("http://localhost:1")


def test_peer_compare_runs_both_servers(
    shared_server: ServerProcess, synth_dir: Path, tmp_path: Path, shipped_bundle: Path
) -> None:
    from bench import peer

    out = tmp_path / "peer"
    rc = peer.main(
        [
            "compare",
            "--url",
            shared_server.url,
            "--bundle",
            str(shipped_bundle),
            "--concurrency",
            "2",
            "--duration",
            "2",
            "--images",
            str(synth_dir),
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    report = json.loads((out / "peer.json").read_text())
    (row,) = report["rows"]
    assert row["concurrency"] == 2
    assert row["ours_pairs_per_s"] > 0
    assert row["peer_pairs_per_s"] > 0
    assert row["ratio"] == pytest.approx(row["ours_pairs_per_s"] / row["peer_pairs_per_s"], rel=0.01)
    assert report["ours_engine"]["runtime"] in ("onnxruntime", "openvino")
    assert "| 2 |" in (out / "peer.md").read_text()
