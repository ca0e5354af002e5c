"""examples/: small real pairs, listed in index.json, and exactly what `python -m model_export examples` makes."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from model_export.examples import SIZE, make_examples
from model_export.synth import real_frames

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def _read(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, path
    return img


def test_committed_examples_are_small_real_pairs() -> None:
    index = json.loads((EXAMPLES / "index.json").read_text())
    folders = sorted(p.name for p in EXAMPLES.iterdir() if p.is_dir())
    assert sorted(e["name"] for e in index) == folders
    assert any(n.startswith("synth-") for n in folders)
    assert any(n.startswith("taxim-") for n in folders)
    total = 0
    for entry in index:
        visual, tactile = EXAMPLES / entry["files"]["visual"], EXAMPLES / entry["files"]["tactile"]
        assert visual.read_bytes()[:3] == b"\xff\xd8\xff"  # JPEG
        assert tactile.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert _read(visual).shape == _read(tactile).shape == (SIZE[1], SIZE[0], 3)
        total += visual.stat().st_size + tactile.stat().st_size
    assert total < 600_000  # a few hundred KB in all


def test_an_example_of_another_sensor_names_one_the_shipped_model_holds() -> None:
    from service.settings import DEFAULT_MODEL_DIR
    from vitapes_bundle.bundle import load_bundle

    sensors = load_bundle(DEFAULT_MODEL_DIR).sensors
    named = [e["sensor"] for e in json.loads((EXAMPLES / "index.json").read_text()) if "sensor" in e]
    assert named == ["gelsight_mini"]
    assert set(named) <= set(sensors)


def test_taxim_examples_hold_the_genuine_frames() -> None:
    frames = real_frames("gelsight")
    for folder in EXAMPLES.glob("taxim-press-*"):
        k = int(folder.name.rsplit("-", 1)[1])
        expected = cv2.resize(frames[k], SIZE, interpolation=cv2.INTER_AREA)
        np.testing.assert_array_equal(_read(folder / "tactile.png"), expected)  # PNG: lossless


def test_the_command_reproduces_the_committed_examples(tmp_path: Path) -> None:
    index = make_examples(tmp_path)
    assert index == json.loads((EXAMPLES / "index.json").read_text())
    for entry in index:
        for path in entry["files"].values():
            made, committed = _read(tmp_path / path), _read(EXAMPLES / path)
            assert np.abs(made.astype(int) - committed.astype(int)).mean() < 0.5, path
