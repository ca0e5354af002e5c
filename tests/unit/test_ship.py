"""`python -m model_export ship`: from tiny generated data to a gated bundle in one command, as a
user runs it, and the checks that leave no bundle behind."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from model_export.__main__ import main
from vitapes_bundle.bundle import load_bundle

pytestmark = pytest.mark.torch  # trains and exports

RUN = {"preset": "tiny", "img_size": 32, "steps": 12, "batch_size": 8, "warmup_steps": 2, "bf16": False}
FAST = {"threads": 2, "progress": False, "calib_pairs": 16, "gate_pairs": 16}


@pytest.fixture(scope="module")
def shipped(tmp_path_factory: pytest.TempPathFactory, synth_dir: Path) -> tuple[Path, Path, dict[str, object]]:
    import contextlib
    import io

    work = tmp_path_factory.mktemp("ship")
    config = work / "run.yaml"
    config.write_text(yaml.safe_dump({**RUN, **FAST, "data": str(synth_dir)}))
    out = work / "models" / "tiny-shipped"
    argv = ["ship", "--config", str(config), "--eval-data", str(synth_dir), "--out", str(out)]
    argv += ["--run-dir", str(work / "runs" / "tiny-shipped"), "--version", "0.2.0"]
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert main(argv) == 0
    text = printed.getvalue()  # NNCF's progress bars come first, then the summary
    return out, work, json.loads(text[text.index('{\n  "bundle"') :])


@pytest.mark.timeout(600)
def test_ship_writes_a_gated_bundle_with_its_measured_card(shipped: tuple[Path, Path, dict[str, object]]) -> None:
    out, work, summary = shipped
    bundle = load_bundle(out)  # the sums, the schema and the gates hold
    manifest = bundle.manifest
    assert manifest.version == "0.2.0"
    assert manifest.provenance is not None
    assert manifest.provenance.config["steps"] == RUN["steps"]
    assert manifest.provenance.data_files  # the split files' sha256
    report = json.loads((work / "runs" / "tiny-shipped" / "eval.json").read_text())
    assert manifest.training.metrics == report["manifest_metrics"]  # evaluate's figures, not typed
    card = (out / "MODEL_CARD.md").read_text()
    assert f"| category_top1 | {100 * report['manifest_metrics']['category_top1']:.1f} |" in card
    assert "Written by `python -m model_export ship`" in card
    precisions = summary["precisions"]
    assert isinstance(precisions, dict)
    # Each precision is in the bundle or named as left out, never both.
    kept, left_out = set(precisions["kept"]), set(precisions["left_out"])
    assert kept == set(manifest.precisions)
    assert not kept & left_out
    for name in left_out:
        assert f"Left out, failing the gate everywhere: {name}" in card
    if "int8" in left_out:
        assert not (out / "model.int8.onnx").exists()
    assert not list(out.parent.glob(".tiny-shipped*"))  # no staging left


@pytest.mark.timeout(600)
def test_ship_again_resumes_and_replaces_the_bundle(
    shipped: tuple[Path, Path, dict[str, object]],
) -> None:
    out, work, _ = shipped
    before = json.loads((out / "manifest.json").read_text())
    argv = ["ship", "--config", str(work / "run.yaml"), "--eval-data", before["training"]["data"], "--out", str(out)]
    argv += ["--run-dir", str(work / "runs" / "tiny-shipped"), "--version", "0.2.1", "--quantize", "none"]
    assert main(argv) == 0
    after = load_bundle(out).manifest
    assert after.version == "0.2.1"
    assert after.training.steps == RUN["steps"]  # no step more: the run was complete
    assert after.precisions == {}


@pytest.mark.timeout(600)
def test_a_failing_parity_check_leaves_no_bundle_and_says_by_how_much(
    shipped: tuple[Path, Path, dict[str, object]], monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import model_export.export

    shipped_out, work, _ = shipped
    monkeypatch.setattr(model_export.export, "PARITY_TOLERANCE", -1.0)  # any difference fails
    out = work / "models" / "never"
    eval_data = json.loads((shipped_out / "manifest.json").read_text())["training"]["data"]
    argv = ["ship", "--config", str(work / "run.yaml"), "--eval-data", eval_data, "--out", str(out)]
    argv += ["--run-dir", str(work / "runs" / "tiny-shipped"), "--quantize", "none"]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert f"no bundle at {out}: export parity check failed: ONNX Runtime differs from torch by more than -1.0" in err
    assert "embedding" in err
    assert not out.exists()
    assert not list(out.parent.glob(".never*"))


def test_eval_data_that_is_no_data_set_exits_2_naming_it(
    tmp_path: Path, synth_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["ship", "--data", str(synth_dir), "--eval-data", str(tmp_path), "--out", str(tmp_path / "b")]
    with pytest.raises(SystemExit) as exit_:
        main([*argv, "--preset", "tiny", "--img-size", "32", "--steps", "1", "--run-dir", str(tmp_path / "r")])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert f"{tmp_path}: no known layout" in err
    assert "Traceback" not in err
