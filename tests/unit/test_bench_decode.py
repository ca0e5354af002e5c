"""bench.decode times the served preprocessing stage by stage on real image files."""

from __future__ import annotations

import json

import pytest

from bench import decode


def test_reports_each_stage_of_both_modalities(capsys: pytest.CaptureFixture[str]) -> None:
    assert decode.main(["--pairs", "2", "--repeats", "1"]) == 0  # examples/: camera JPEG, tactile PNG
    report = json.loads(capsys.readouterr().out)
    assert report["pairs"] == 2
    for modality in ("visual", "tactile"):
        stages = report[modality]
        assert all(stages[k] > 0 for k in ("decode_ms", "resize_ms", "normalise_ms"))
        assert len(stages["size"]) == 2
    parts = sum(report[m][k] for m in ("visual", "tactile") for k in ("decode_ms", "resize_ms", "normalise_ms"))
    assert report["per_pair_ms"] == pytest.approx(parts, abs=0.01)
