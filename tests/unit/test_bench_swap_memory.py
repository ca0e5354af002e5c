"""bench.swap_memory's pieces that need no server: the versions it adds to a repository (hard links,
their own version) and the interleaved order of its servers."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bench.swap_memory import add_version, order, parse_args


def test_a_version_is_the_bundle_hard_linked_with_its_own_version(tmp_path: Path) -> None:
    bundle = tmp_path / "my-model"
    (bundle / "sensors").mkdir(parents=True)
    (bundle / "model.onnx").write_bytes(b"weights")
    (bundle / "sensors" / "gelsight.png").write_bytes(b"frame")
    (bundle / "manifest.json").write_text(json.dumps({"name": "my-model", "version": "1.3.0"}))
    add_version(tmp_path / "repo", bundle, 4)
    folder = tmp_path / "repo" / "my-model" / "4"
    assert json.loads((folder / "manifest.json").read_text()) == {"name": "my-model", "version": "1.0.4"}
    assert (folder / "model.onnx").stat().st_ino == (bundle / "model.onnx").stat().st_ino  # no copy
    assert (folder / "sensors" / "gelsight.png").read_bytes() == b"frame"


def test_servers_run_interleaved() -> None:
    assert order([0, 2], 1) == [0, 2]
    assert order([0, 2], 2) == [0, 2, 2, 0]
    assert order([0, 1, 2], 3) == [0, 1, 2, 2, 1, 0, 0, 1, 2]


def test_arguments_are_bounded(tmp_path: Path) -> None:
    with pytest.raises(SystemExit):
        parse_args(["--bundle", str(tmp_path)])  # no manifest.json
    (tmp_path / "manifest.json").write_text("{}")
    with pytest.raises(SystemExit):
        parse_args(["--bundle", str(tmp_path), "--swaps", "500"])
    assert parse_args(["--bundle", str(tmp_path)]).arenas == [0, 2]
