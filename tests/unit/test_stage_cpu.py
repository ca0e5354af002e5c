"""The CPU clock by stage (/stats' cpu_ms) and bench.saturation's per-pair figures made from it."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from bench.frames import write_pairs
from bench.saturation import per_pair_ms
from service.serving.stage_cpu import STAGES, StageCpu
from tests.helpers import ROOT
from vitapes_bundle.bundle import load_bundle
from vitapes_bundle.preprocess import load_rgb


def _spin(seconds: float) -> None:
    end = time.thread_time() + seconds
    while time.thread_time() < end:  # simulates work: CPU time, which a sleep would not use
        pass


def test_a_stage_counts_its_threads_cpu_time_also_when_it_raises() -> None:
    cpu = StageCpu()
    assert cpu.call("decode", lambda: (_spin(0.02), 7)[1]) == 7
    with pytest.raises(ValueError, match="invalid literal"):
        cpu.call("resize", lambda: (_spin(0.01), int("x")))
    time.sleep(0.05)  # simulates waiting: no CPU, so nothing is counted for it
    snap = cpu.snapshot()
    assert set(snap) == set(STAGES)
    assert 20 <= snap["decode"] < 40
    assert 10 <= snap["resize"] < 30
    assert snap["parse"] == snap["normalise"] == snap["postprocess"] == 0


def test_per_pair_figures_divide_by_the_pairs_served_between_the_readings() -> None:
    before = (100, {"parse": 10.0, "decode": 50.0, "postprocess": 5.0})
    after = (150, {"parse": 20.0, "decode": 150.0, "postprocess": 30.0})
    shares = {"engine": 150.0, "event loop": 10.0, "decode": 25.0, "parse": 2.0}  # % of a core over 2 s
    figures = per_pair_ms(before, after, shares, seconds=2.0)
    assert figures == {
        "parse": 0.2,
        "decode": 2.0,
        "postprocess": 0.5,
        "engine": 59.5,  # 150% of a core for 2 s over 50 pairs, less the postprocess counted with it
        "event_loop": 4.0,
        "decode_threads": 10.0,
        "parse_thread": 0.8,
    }
    assert per_pair_ms(after, after, shares, 2.0) is None  # no pair served: no figure
    assert "engine" not in (per_pair_ms(before, after, None, 2.0) or {})


def test_frames_at_another_size_and_as_a_preparing_client_sends_them(tmp_path: Path) -> None:
    assert write_pairs(ROOT / "examples", tmp_path / "big", (640, 480)) >= 6
    for pair in (tmp_path / "big").iterdir():
        for name in ("visual.jpg", "tactile.png"):
            img = cv2.imread(str(pair / name), cv2.IMREAD_UNCHANGED)
            assert img.shape == (480, 640, 3), pair / name
    bundle_dir = ROOT / "models" / "vitapes-tag-synth"
    bundle = load_bundle(bundle_dir)
    write_pairs(ROOT / "examples", tmp_path / "prepared", None, bundle_dir)
    pair = tmp_path / "prepared" / "taxim-press-3"
    for name, source, spec in (
        ("visual.png", "visual.jpg", bundle.visual_spec),
        ("tactile.png", "tactile.png", bundle.tactile_spec),
    ):
        written = cv2.cvtColor(cv2.imread(str(pair / name), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        expected = load_rgb((ROOT / "examples" / "taxim-press-3" / source).read_bytes(), spec)
        assert np.array_equal(written, expected), name  # PNG is lossless: the server's own pixels
