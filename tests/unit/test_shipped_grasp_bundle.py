"""The committed grasp bundle: two tactile sensors, a grasp head, fp32 served by `auto`, small, and it
scores what its manifest claims on fresh grasps of the same generator (a seed it never saw)."""

from __future__ import annotations

from pathlib import Path

import pytest

from model_export.data.samples import load_set
from model_export.evaluate import BundleRunner, top1
from model_export.grasp_synth import generate_grasps
from service.engines.selection import choose
from service.settings import Settings
from tests.helpers import ROOT
from vitapes_bundle.bundle import load_bundle

BUNDLE = ROOT / "models" / "vitapes-grasp-synth"
MARGIN = 0.07  # 240 fresh grasps of 240 new objects: about 3 standard errors at 87.5% accuracy


def test_manifest_declares_two_sensors_and_the_grasp_head() -> None:
    bundle = load_bundle(BUNDLE)
    m = bundle.manifest
    assert m.architecture.tactile_channels == 6
    assert bundle.pair_fields == ("visual", "tactile", "tactile_b")
    assert m.inputs.tactile_b is not None
    assert tuple(m.inputs.tactile_b.channels) == (3, 6)
    assert [(h.name, h.labels) for h in m.outputs.heads] == [("grasp", ["success", "failure"])]
    assert not m.precisions  # fp32 only
    assert (BUNDLE / "model.onnx").stat().st_size < 8 * 1024 * 1024
    assert set(bundle.references.labels) == {"success", "failure"}
    choice = choose(Settings(), bundle)  # auto, with no int8 or bf16 verified: ONNX Runtime fp32
    assert (choice.runtime, choice.precision, choice.verified) == ("onnxruntime", "fp32", True)


@pytest.mark.slow
def test_grasp_bundle_scores_within_margin_of_its_manifest(tmp_path: Path) -> None:
    bundle = load_bundle(BUNDLE)
    claimed = bundle.manifest.training.metrics["grasp_top1"]
    generate_grasps(tmp_path, n=240, seed=4242, per_object=1, test_fraction=1.0, workers=2, progress=False)
    data = load_set(tmp_path, "test", bundle.visual_spec.size)
    out = BundleRunner(bundle).run(data.visual_or_blank(), data.tactile)
    assert top1(out["grasp_logits"], data.labels["grasp"]) >= claimed - MARGIN
