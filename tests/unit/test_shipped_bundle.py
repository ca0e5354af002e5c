"""The committed material bundles (the default and its Minimal size): they verify, and they score
what their model cards say on fresh data."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import onnx
import pytest

from model_export.data.tag import labels_of, load_pairs, read_split
from model_export.evaluate import BundleRunner, top1, zero_shot
from model_export.half_weights import has_half_weights
from model_export.synth import generate
from service.settings import DEFAULT_MODEL_DIR
from vitapes_bundle.bundle import load_bundle

MINIMAL_DIR = DEFAULT_MODEL_DIR.parent / "vitapes-tag-synth-minimal"
MATERIAL_BUNDLES = pytest.mark.parametrize("bundle_dir", [DEFAULT_MODEL_DIR, MINIMAL_DIR], ids=lambda p: p.name)

# 400 fresh pairs of 100 unseen instances (seed 4244); pairs of one instance are alike, so the
# instances set the error: about 2.7 points at 92%, and 7 points is over 2.5 of them. (800 pairs of
# 200 instances halved the error and took 140 s of this suite on a 2-core first-generation EPYC.) A set
# of 200 pairs (50 instances, seed 4242) was too small to tell: 1.0.0 scored 88.5% category there and
# 1.1.0 85.5%, against 94.4% and 92.1% on the 800 (the card's 500 evaluation pairs: 94.8% and 95.2%;
# 1.1.1: 93.5% on the 800, 95.6% there; 1.2.0: 93.9% and 96.2%).
MARGIN = 0.07
# Zero-shot against 200 fresh references (10 per category; the card's figures use 500) finds fewer
# near neighbours: 1.0.0 measured 80.0% here against the card's 91.2% same-sensor (and 68.5% against
# 66.2% cross-sensor), so the margin is wider: the gap seen plus about 1.5 standard errors.
ZERO_SHOT_MARGIN = 0.15


@pytest.fixture(scope="module")
def fresh_both_sensors(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The same 400 fresh contacts (100 unseen instances) rendered by each sensor: half queries
    (test.txt), half zero-shot references from other instances (train.txt), as `evaluate` splits."""
    folders = {}
    for sensor in ("gelsight", "gelsight_mini"):
        folders[sensor] = tmp_path_factory.mktemp(sensor)
        generate(
            folders[sensor], n=400, seed=4243, sensor=sensor, contacts=4, test_fraction=0.5, workers=2, progress=False
        )
    return folders


@pytest.mark.slow
@pytest.mark.timeout(1200)  # 800 fresh pairs rendered, then every head and zero-shot on both sensors
def test_shipped_bundle_holds_its_card_on_each_sensor(
    shipped_bundle: Path, fresh_both_sensors: dict[str, Path]
) -> None:
    """Trained on GelSight frames only: same-sensor and GelSight Mini figures both hold on pairs of
    instances the model never saw, within the stated margins of the manifest's (the card's) figures."""
    bundle = load_bundle(shipped_bundle)
    claimed = bundle.manifest.training.metrics
    runner = BundleRunner(bundle)
    emb, category = bundle.manifest.outputs.embedding.onnx_name, bundle.manifest.outputs.heads[0].onnx_name
    size = bundle.visual_spec.size

    def run(sensor: str, split: str) -> tuple[dict[str, np.ndarray], np.ndarray]:
        items = read_split(fresh_both_sensors[sensor], split)
        v, t = load_pairs(fresh_both_sensors[sensor], items, size, cache=False, progress=False)
        # a model fed difference frames takes each sensor's frames against that sensor's no-contact frame
        spec = bundle.tactile_spec_for(sensor) if bundle.manifest.preprocess.tactile_reference else None
        return runner.run(v, t, tactile=spec), labels_of(items)["category"]

    refs, ref_labels = run("gelsight", "train")
    measured = {}
    for sensor, (head_key, zs_key) in {
        "gelsight": ("category_top1", "zero_shot_top1_same_sensor"),
        "gelsight_mini": ("cross_sensor_category_top1", "zero_shot_top1_cross_sensor"),
    }.items():
        out, labels = run(sensor, "test")
        measured[head_key] = top1(out[category], labels)
        measured[zs_key] = zero_shot(out[emb], labels, refs[emb], ref_labels)
    for key, value in measured.items():
        margin = ZERO_SHOT_MARGIN if key.startswith("zero_shot") else MARGIN
        assert value >= claimed[key] - margin, (key, value, claimed[key], measured)


@pytest.mark.slow
@pytest.mark.timeout(900)  # fresh_test_set's 400 pairs, then the bundle over them
@MATERIAL_BUNDLES
def test_shipped_bundle_scores_within_margin_of_its_card(bundle_dir: Path, fresh_test_set: Path) -> None:
    bundle = load_bundle(bundle_dir)
    claimed = bundle.manifest.training.metrics
    items = read_split(fresh_test_set, "test")
    v, t = load_pairs(fresh_test_set, items, bundle.visual_spec.size, cache=False, progress=False)
    out = BundleRunner(bundle).run(v, t)
    labels = labels_of(items)
    for head in bundle.manifest.outputs.heads:
        measured = top1(out[head.onnx_name], labels[head.name])
        assert measured >= claimed[f"{head.name}_top1"] - MARGIN, (head.name, measured, claimed)


@MATERIAL_BUNDLES
def test_model_card_reports_the_manifest_metrics(bundle_dir: Path) -> None:
    metrics = json.loads((bundle_dir / "manifest.json").read_text())["training"]["metrics"]
    card = (bundle_dir / "MODEL_CARD.md").read_text()
    for key in (
        "category_top1",
        "hardness_top1",
        "texture_top1",
        "zero_shot_top1_same_sensor",
        "zero_shot_top1_cross_sensor",
    ):
        shown = f"{100 * metrics[key]:.1f}"
        assert re.search(rf"\b{re.escape(shown)}\b", card), f"{key} = {shown}% is not in MODEL_CARD.md"
    assert np.isfinite(list(metrics.values())).all()


@pytest.mark.slow
@pytest.mark.timeout(1200)  # every runtime and precision over 200 fresh pairs
def test_every_verified_precision_meets_the_gate_on_fresh_pairs(shipped_bundle: Path, fresh_test_set: Path) -> None:
    from model_export.quantize import check_precisions, int8_files
    from service.engines.selection import cpu_cannot_run, cpu_flags

    bundle = load_bundle(shipped_bundle)
    assert "int8" in bundle.manifest.precisions, "the shipped bundle should carry its int8 model"
    checks = check_precisions(bundle, int8_files(bundle), fresh_test_set, limit=200, threads=2)
    expected = {("onnxruntime", "int8"), ("openvino", "fp32"), ("openvino", "int8"), ("openvino", "bf16")}
    if cpu_cannot_run("bf16", cpu_flags()):  # OpenVINO would run bf16 as fp32 here: checked where it runs
        expected.discard(("openvino", "bf16"))
    assert set(checks) == expected
    for (runtime, precision), check in checks.items():
        if bundle.verified(runtime, precision):  # what the manifest promises holds on pairs it never saw
            assert not check.failures(), (runtime, precision, check)


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_the_minimal_models_int8_meets_the_gate_on_fresh_pairs(fresh_test_set: Path) -> None:
    from model_export.quantize import check_precisions

    bundle = load_bundle(MINIMAL_DIR)
    int8 = {"onnxruntime": bundle.file_for("int8", "onnxruntime")}  # the one int8 file it ships
    checks = check_precisions(bundle, int8, fresh_test_set, limit=200, threads=2)
    assert not checks[("onnxruntime", "int8")].failures(), checks[("onnxruntime", "int8")]


@pytest.mark.slow
@pytest.mark.timeout(900)
@MATERIAL_BUNDLES
def test_the_declared_decoding_meets_the_gate_on_fresh_pairs(bundle_dir: Path, fresh_test_set: Path) -> None:
    from model_export.decode_check import TRAINED, check_decode

    bundle = load_bundle(bundle_dir)
    decode, resize = bundle.manifest.preprocess.decode, bundle.manifest.preprocess.resize
    # each card's "Decoding" section: both declare the training's own decoding since 1.3.0 (their
    # token pruning's choice of patches moved too much under the faster one), which must then be
    # declared without a check to carry; another decoding declared must pass its check here
    if (decode, resize) == TRAINED:
        assert bundle.manifest.preprocess.decode_check is None
        return
    check, _ = check_decode(bundle, fresh_test_set, limit=200, others=False, decode=decode, resize=resize)
    assert check.pairs == 200
    assert not check.failures(), check


def test_the_minimal_bundle_is_the_papers_smallest_size_of_the_default() -> None:
    """Minimal (D 384, L 3, h 3), trained from scratch (1.2.0), then pruned to 49 tactile patches
    and distilled from the default (1.3.0), with the default's heads, labels, inputs and sensors, a
    verified int8 file, and at least 90% category on its card's evaluation set and 85% on GelSight
    Mini frames (issue 23)."""
    small, default = load_bundle(MINIMAL_DIR), load_bundle(DEFAULT_MODEL_DIR)
    arch = small.manifest.architecture
    assert (arch.embed_dim, arch.depth, arch.num_heads) == (384, 3, 3)
    assert default.manifest.architecture.depth == 6
    assert [(h.name, h.labels) for h in small.manifest.outputs.heads] == [
        (h.name, h.labels) for h in default.manifest.outputs.heads
    ]
    assert small.manifest.preprocess.tactile_reference
    assert set(small.sensors) == set(default.sensors)
    # ONNX Runtime's dynamic int8 file only (it pays on AVX2 CPUs), checked against ONNX Runtime fp32
    # (and, since 1.3.0, run by OpenVINO too: check-precisions --write)
    assert small.file_for("int8", "onnxruntime").name == "model.int8.ort-dynamic.onnx"
    assert not (MINIMAL_DIR / "model.int8.onnx").exists()
    assert small.verified("onnxruntime", "int8")
    # the stem's MatMuls in float: quantised, they missed the gate for 1.2.0 (its card, Precisions)
    int8 = onnx.load(str(small.file_for("int8", "onnxruntime"))).graph.node
    assert {n.op_type for n in int8 if n.name.startswith("/model/stem/") and "MatMul" in n.op_type} == {"MatMul"}
    assert small.manifest.training.metrics["category_top1"] >= 0.90
    assert small.manifest.training.metrics["cross_sensor_category_top1"] >= 0.85
    # 1.3.0: the 1500 steps from scratch of 1.2.0 (models/SCALING.md), then 300 of distillation
    assert small.manifest.training.steps == 300
    assert small.manifest.architecture.tactile_keep == 49
    assert (MINIMAL_DIR / "model.onnx").stat().st_size < (DEFAULT_MODEL_DIR / "model.onnx").stat().st_size * 0.6
    assert has_half_weights(onnx.load(str(MINIMAL_DIR / "model.onnx")))  # stored float16, computed in float32
