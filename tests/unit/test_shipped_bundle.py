"""The committed default bundle: it verifies, and it scores what its model card says on fresh data."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from model_export.data.tag import labels_of, load_pairs, read_split
from model_export.evaluate import BundleRunner, top1
from model_export.synth import generate
from service.bundle import load_bundle

MARGIN = 0.07  # 200 fresh pairs: about 3 standard errors at 90% accuracy


@pytest.fixture(scope="module")
def fresh_test_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Unseen instances (a seed used neither for training nor for the model card's evaluation)."""
    out = tmp_path_factory.mktemp("fresh")
    generate(out, n=200, seed=4242, contacts=4, test_fraction=1.0, workers=2, progress=False)
    return out


@pytest.mark.slow
def test_shipped_bundle_scores_within_margin_of_its_card(shipped_bundle: Path, fresh_test_set: Path) -> None:
    bundle = load_bundle(shipped_bundle)
    claimed = bundle.manifest.training.metrics
    items = read_split(fresh_test_set, "test")
    v, t = load_pairs(fresh_test_set, items, bundle.visual_spec.size, cache=False, progress=False)
    out = BundleRunner(bundle).run(v, t)
    labels = labels_of(items)
    for head in bundle.manifest.outputs.heads:
        measured = top1(out[head.onnx_name], labels[head.name])
        assert measured >= claimed[f"{head.name}_top1"] - MARGIN, (head.name, measured, claimed)


def test_model_card_reports_the_manifest_metrics(shipped_bundle: Path) -> None:
    metrics = json.loads((shipped_bundle / "manifest.json").read_text())["training"]["metrics"]
    card = (shipped_bundle / "MODEL_CARD.md").read_text()
    for key in ("category_top1", "hardness_top1", "texture_top1", "zero_shot_top1_same_sensor",
                "zero_shot_top1_cross_sensor"):
        shown = f"{100 * metrics[key]:.1f}"
        assert re.search(rf"\b{re.escape(shown)}\b", card), f"{key} = {shown}% is not in MODEL_CARD.md"
    assert np.isfinite(list(metrics.values())).all()


@pytest.mark.slow
def test_every_verified_precision_meets_the_gate_on_fresh_pairs(shipped_bundle: Path, fresh_test_set: Path) -> None:
    from model_export.quantize import check_precisions

    bundle = load_bundle(shipped_bundle)
    assert "int8" in bundle.manifest.precisions, "the shipped bundle should carry its int8 model"
    checks = check_precisions(bundle, bundle.file_for("int8"), fresh_test_set, limit=200, threads=2)
    assert set(checks) >= {("onnxruntime", "int8"), ("openvino", "int8"), ("openvino", "bf16")}
    for (runtime, precision), check in checks.items():
        if bundle.verified(runtime, precision):  # what the manifest promises holds on pairs it never saw
            assert not check.failures(), (runtime, precision, check)
