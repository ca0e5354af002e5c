"""The training pipeline end to end on a tiny config: train -> checkpoint -> resume -> export -> bundle -> evaluate.

The CLI's commands return 0 or raise, so the tests check what each command wrote."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from model_export.__main__ import main as cli
from vitapes_bundle.bundle import load_bundle


@pytest.mark.slow
@pytest.mark.torch
def test_tiny_train_export_evaluate(synth_dir: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    common = [
        "--data",
        str(synth_dir),
        "--out",
        str(run),
        "--preset",
        "tiny",
        "--batch-size",
        "8",
        "--warmup-steps",
        "2",
        "--threads",
        "1",
    ]
    cli(["train", *common, "--steps", "4"])
    assert (run / "last.safetensors").exists()
    assert (run / "final.safetensors").exists()
    cli(["train", *common, "--steps", "6"])  # resumes from last.* at step 4
    assert json.loads((run / "final.json").read_text())["step"] == 6
    bundle_dir = tmp_path / "bundle"
    cli(
        [
            "export",
            "--checkpoint",
            str(run / "final.safetensors"),
            "--out",
            str(bundle_dir),
            "--references-data",
            str(synth_dir),
            "--per-class",
            "1",
        ]
    )
    bundle = load_bundle(bundle_dir)
    assert bundle.manifest.architecture.preset == "tiny"
    assert len(bundle.references.ids) > 0
    report_path = tmp_path / "eval.json"
    cli(["evaluate", "--bundle", str(bundle_dir), "--data", str(synth_dir), "--json", str(report_path)])
    report = json.loads(report_path.read_text())
    for key in ("category_top1", "hardness_top1", "texture_top1", "zero_shot_top1_same_sensor"):
        assert 0.0 <= report[key] <= 1.0
    assert list(report["tactile_masking_category_top1"]) == ["0.0", "0.2", "0.4", "0.6", "0.8", "1.0"]
    assert set(report["category_top1_by_feel"]) == {"twins", "others"}  # the generator's categories
    assert "category_top1_by_feel" not in report["manifest_metrics"]


def test_the_feel_split_names_the_generators_eight_twin_categories() -> None:
    from model_export.evaluate import top1_by_feel
    from model_export.materials import CATEGORIES

    names = [c[0] for c in CATEGORIES]
    labels = np.arange(len(names))
    split = top1_by_feel(np.eye(len(names))[labels], labels, names)  # every answer right
    assert split == {"twins": 1.0, "others": 1.0}
    twins = {"Glass", "Metal", "Plastic", "Tile", "Leather", "Paper", "Brick", "Gravel"}  # the README's pairs
    wrong = np.array([(i + 1) % len(names) if n in twins else i for i, n in enumerate(names)])
    assert top1_by_feel(np.eye(len(names))[wrong], labels, names) == {"twins": 0.0, "others": 1.0}
    assert top1_by_feel(np.eye(2)[[0, 1]], np.array([0, 1]), ["a", "b"]) is None


@pytest.mark.slow
@pytest.mark.torch
def test_mae_and_linear_probe_modes_run(synth_dir: Path, tmp_path: Path) -> None:
    common = [
        "--data",
        str(synth_dir),
        "--preset",
        "tiny",
        "--batch-size",
        "8",
        "--warmup-steps",
        "1",
        "--threads",
        "1",
        "--steps",
        "2",
    ]
    cli(["train", *common, "--out", str(tmp_path / "sup")])
    assert json.loads((tmp_path / "sup" / "final.json").read_text())["step"] == 2
    cli(["train", *common, "--out", str(tmp_path / "mae"), "--mode", "mae"])
    # the paper's SSL protocol: MAE-pretrained encoder, frozen, plus linear heads
    cli(
        [
            "train",
            *common,
            "--out",
            str(tmp_path / "probe"),
            "--mode",
            "linear-probe",
            "--init",
            str(tmp_path / "mae" / "final.safetensors"),
        ]
    )
    from model_export.training.checkpoints import load_checkpoint

    probe, _ = load_checkpoint(tmp_path / "probe" / "final")
    mae, _ = load_checkpoint(tmp_path / "mae" / "final")
    for name, tensor in mae.state_dict().items():  # the encoder did not move during the probe
        if not name.startswith("heads."):
            assert (probe.state_dict()[name] == tensor).all(), name


@pytest.mark.torch  # the `train` verb loads model_export.train, which imports torch
def test_train_names_a_missing_input_instead_of_a_traceback(synth_dir: Path, tmp_path: Path) -> None:
    missing = tmp_path / "no_contact.png"
    with pytest.raises(SystemExit, match=rf"--tactile-reference {missing}: no such file"):
        cli(["train", "--data", str(synth_dir), "--out", str(tmp_path / "run"), "--tactile-reference", str(missing)])
    with pytest.raises(SystemExit, match="--init .*: no such file"):
        cli(
            [
                "train",
                "--data",
                str(synth_dir),
                "--out",
                str(tmp_path / "run"),
                "--init",
                str(tmp_path / "x.safetensors"),
            ]
        )
