"""bench/efficiency.py: the study's tables from an engine.json and evaluate --json files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bench.efficiency import fresh_table, table, variant_row

pytestmark = pytest.mark.unit


def _metrics(category: float, data: str) -> dict[str, object]:
    return {
        "data": data,
        "category_top1": category,
        "hardness_top1": 0.95,
        "texture_top1": 0.98,
        "cross_sensor_category_top1": 0.89,
    }


def test_rows_carry_speed_accuracy_and_the_fresh_sets(tmp_path: Path) -> None:
    engine = {
        "gflop_per_pair": {"pruned": 3.69},
        "rows": [
            {"engine": "pruned onnxruntime fp32", "batch": 1, "pairs_per_s": 29.1},
            {"engine": "pruned onnxruntime fp32", "batch": 8, "pairs_per_s": 31.56},
            {"engine": "pruned onnxruntime int8", "batch": 8, "pairs_per_s": 41.98},
            {"engine": "other onnxruntime fp32", "batch": 8, "pairs_per_s": 10.0},
        ],
    }
    files = {}
    for name, category, data in (("eval", 0.962, "data/eval"), ("a", 0.952, "data/fresh4244"), ("b", 0.954, "data/f5")):
        files[name] = tmp_path / f"{name}.json"
        files[name].write_text(json.dumps(_metrics(category, data)))
    row = variant_row(f"K49=pruned:{files['eval']},{files['a']},{files['b']}", engine, {})
    assert row["gflop"] == 3.69
    assert "| K49 | 3.69 | 29.10 / 31.56 | - / 41.98 | 96.2 | 95.0 | 98.0 | 89.0 |" in table([row])
    fresh = fresh_table([row, variant_row(f"plain=pruned:{files['eval']}", engine, {})])
    assert "| K49 | 95.2 / 95.0 / 98.0, 89.0 | 95.4 / 95.0 / 98.0, 89.0 |" in fresh
    assert "| plain | - | - |" in fresh
    # one precision alone: a variant that is one model file
    int8_only = variant_row(f"int8 only=pruned#int8:{files['eval']}", engine, {})
    assert "| int8 only | 3.69 | - / - | - / 41.98 |" in table([int8_only])
    with pytest.raises(SystemExit, match="#fp32 or #int8"):
        variant_row(f"x=pruned#fp16:{files['eval']}", engine, {})


def test_a_name_the_engine_did_not_time_is_refused(tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match="no ONNX Runtime rows"):
        variant_row("x=missing", {"gflop_per_pair": {"missing": 1.0}, "rows": []}, {})


def test_labels_of_close_points_do_not_overlap() -> None:
    """place_labels moves a label off the ones placed before it: five points nearly on top of each
    other get five label boxes that do not intersect."""
    matplotlib = pytest.importorskip("matplotlib")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bench.efficiency import place_labels

    fig, ax = plt.subplots(figsize=(10, 6))
    points = [(20.0 + 0.1 * i, 95.0 + 0.01 * i, f"variant number {i}") for i in range(5)]
    ax.scatter([p[0] for p in points], [p[1] for p in points])
    ax.set_xlim(0, 60)
    ax.set_ylim(90, 100)
    place_labels(ax, points)
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
    boxes = [text.get_window_extent(renderer) for text in ax.texts]
    plt.close(fig)
    assert len(boxes) == 5
    for i, a in enumerate(boxes):
        for b in boxes[i + 1 :]:
            assert not a.overlaps(b), (a, b)
