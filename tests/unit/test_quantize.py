"""model_export.quantize on a tiny exported bundle: the int8 model goes into the bundle with its
sha256, every runtime/precision is measured against ONNX Runtime fp32, and the service serves it."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest

from model_export.quantize import FLOAT_PATTERN, INT8_FILE, ORT_DYNAMIC_FILE, quantize_bundle
from service.engines import open_engine
from service.engines.selection import cpu_cannot_run, cpu_flags
from service.errors import BundleError
from service.settings import Settings
from vitapes_bundle.bundle import load_bundle, sha256_of

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def int8_bundle(tiny_bundle: Path, synth_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    folder = tmp_path_factory.mktemp("quantized") / "tiny-int8"
    shutil.copytree(tiny_bundle, folder)
    report = quantize_bundle(folder, synth_dir, calib_pairs=16, eval_pairs=24, threads=2)
    return folder, report


def test_the_int8_model_is_listed_with_its_sum_and_checks(int8_bundle: tuple[Path, dict]) -> None:
    folder, report = int8_bundle
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["files"][INT8_FILE]["sha256"] == sha256_of(folder / INT8_FILE)
    int8 = manifest["precisions"]["int8"]
    assert int8["file"] == INT8_FILE
    assert "calibration pairs" in int8["method"]
    assert {c["runtime"] for c in int8["checks"]} == {"onnxruntime", "openvino"}
    if cpu_cannot_run("bf16", cpu_flags()):  # OpenVINO would run bf16 as fp32 here: nothing verified
        assert "bf16" not in manifest["precisions"]
    else:
        assert {c["runtime"] for c in manifest["precisions"]["bf16"]["checks"]} == {"openvino"}
    for check in int8["checks"]:
        assert check["pairs"] == 24
        assert set(check["top1_agreement"]) == {"category", "hardness", "texture"}
        assert -1.0 <= check["min_cosine"] <= 1.0
    assert report["calibration_pairs"] == 16
    assert set(report["checks"]) >= {"onnxruntime int8", "openvino int8"}


def test_ort_dynamic_adds_onnxruntimes_own_int8_file(
    int8_bundle: tuple[Path, dict], synth_dir: Path, tmp_path: Path
) -> None:
    folder = tmp_path / "b"
    shutil.copytree(int8_bundle[0], folder)
    before = json.loads((folder / "manifest.json").read_text())["precisions"]["int8"]["checks"]
    report = quantize_bundle(folder, synth_dir, method="ort-dynamic", eval_pairs=24, threads=2)
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["files"][ORT_DYNAMIC_FILE]["sha256"] == sha256_of(folder / ORT_DYNAMIC_FILE)
    int8 = manifest["precisions"]["int8"]
    assert int8["file"] == INT8_FILE  # OpenVINO's file stays
    ort = next(c for c in int8["checks"] if c["runtime"] == "onnxruntime")
    assert (ort["file"], ort["pairs"]) == (ORT_DYNAMIC_FILE, 24)
    assert ort["cpu"]
    assert ort["method"].startswith("onnxruntime dynamic quantisation")
    assert [c for c in int8["checks"] if c["runtime"] == "openvino"] == [
        c for c in before if c["runtime"] == "openvino"
    ]
    assert report["checks"]["onnxruntime int8"]["file"] == ORT_DYNAMIC_FILE
    bundle = load_bundle(folder)
    assert bundle.file_for("int8", "onnxruntime") == folder / ORT_DYNAMIC_FILE
    assert bundle.file_for("int8", "openvino") == folder / INT8_FILE
    nodes = onnx.load(str(folder / ORT_DYNAMIC_FILE)).graph.node
    ops = {n.op_type for n in nodes}
    assert "DynamicQuantizeLinear" in ops or "DynamicQuantizeMatMul" in ops, ops
    # the stem's MatMuls stay float, as in the static file (FLOAT_PATTERN)
    stem = {n.name: n.op_type for n in nodes if "/stem/" in n.name and "MatMul" in n.op_type}
    assert stem, "the tiny model should have a stem"
    assert set(stem.values()) == {"MatMul"}, stem


def test_the_float_scope_stays_float(int8_bundle: tuple[Path, dict]) -> None:
    import re

    import onnx

    graph = onnx.load(str(int8_bundle[0] / INT8_FILE)).graph
    producers = {o: n for n in graph.node for o in n.output}
    kept = [n for n in graph.node if re.fullmatch(FLOAT_PATTERN, n.name) and n.op_type in ("Conv", "MatMul")]
    assert kept, "the patch embedding and the stem should be in the graph"
    for node in kept:  # no activation of these nodes comes through a DequantizeLinear
        assert producers.get(node.input[0]) is None or producers[node.input[0]].op_type != "DequantizeLinear", node.name
    assert any(n.op_type == "QuantizeLinear" for n in graph.node)


def test_a_tampered_int8_file_is_refused(int8_bundle: tuple[Path, dict], tmp_path: Path) -> None:
    copy = tmp_path / "b"
    shutil.copytree(int8_bundle[0], copy)
    with (copy / INT8_FILE).open("ab") as f:
        f.write(b"\0")
    with pytest.raises(BundleError, match=INT8_FILE):
        load_bundle(copy)


@pytest.mark.parametrize(
    ("runtime", "precision"),
    [("onnxruntime", "int8"), ("openvino", "int8"), ("openvino", "bf16"), ("openvino", "fp32")],
)
def test_each_engine_agrees_with_fp32(int8_bundle: tuple[Path, dict], runtime: str, precision: str) -> None:
    bundle = load_bundle(int8_bundle[0])
    rng = np.random.default_rng(0)
    inputs = {
        "visual": rng.standard_normal((3, 3, 32, 32)).astype(np.float32),
        "tactile": rng.standard_normal((3, 3, 32, 32)).astype(np.float32),
    }
    fp32, _ = open_engine(Settings(model_dir=bundle.path, runtime="onnxruntime", precision="fp32"), bundle)
    engine, choice = open_engine(
        Settings(
            model_dir=bundle.path, runtime=runtime, precision=precision, max_batch_size=4, max_pairs_per_request=4
        ),
        bundle,
    )
    assert (choice.runtime, choice.precision) == (runtime, precision)
    a, b = fp32.infer(inputs)["embedding"], engine.infer(inputs)["embedding"]
    assert b.shape == a.shape == (3, 32)
    cos = np.sum(a * b, 1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    assert cos.min() > 0.9, cos  # loose: a random tiny model; the real gate is measured on the shipped one
    assert engine.info()["runtime"] == runtime


def test_check_precisions_write_records_what_it_measured(
    int8_bundle: tuple[Path, dict], tiny_bundle: Path, synth_dir: Path, tmp_path: Path
) -> None:
    """`check-precisions --write`: a fp32-only bundle gains the OpenVINO fp32 check it measured
    (verified where it passes); a bundle with int8 gets each runtime's check replaced, its file kept."""
    from model_export.__main__ import main

    plain = tmp_path / "plain"
    shutil.copytree(tiny_bundle, plain)
    main(["check-precisions", "--bundle", str(plain), "--data", str(synth_dir), "--pairs", "8", "--write"])
    precisions = json.loads((plain / "manifest.json").read_text())["precisions"]
    assert set(precisions) == {"fp32"} | ({"bf16"} if not cpu_cannot_run("bf16", cpu_flags()) else set())
    (check,) = precisions["fp32"]["checks"]
    assert (check["runtime"], check["pairs"], precisions["fp32"]["file"]) == ("openvino", 8, "model.onnx")
    bundle = load_bundle(plain)
    assert bundle.verified("openvino", "fp32") == (not bundle.check("openvino", "fp32").failures())

    quantized = tmp_path / "int8"
    shutil.copytree(int8_bundle[0], quantized)
    quantize_bundle(quantized, synth_dir, method="ort-dynamic", eval_pairs=24, threads=2)
    main(["check-precisions", "--bundle", str(quantized), "--data", str(synth_dir), "--pairs", "8", "--write"])
    int8 = json.loads((quantized / "manifest.json").read_text())["precisions"]["int8"]
    assert sorted(c["runtime"] for c in int8["checks"]) == ["onnxruntime", "openvino"]
    assert all(c["pairs"] == 8 for c in int8["checks"])  # measured now: the 24-pair checks are replaced
    assert load_bundle(quantized).file_for("int8", "onnxruntime") == quantized / ORT_DYNAMIC_FILE


def test_check_precisions_measures_a_candidate_int8_file(
    int8_bundle: tuple[Path, dict], synth_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`check-precisions --int8-file F`: F is measured as ONNX Runtime's int8 (a file the bundle does
    not hold, so nothing may be written), and the report names it."""
    from model_export.__main__ import main
    from model_export.quantize import quantize_ort_dynamic

    bundle_dir = int8_bundle[0]
    candidate = tmp_path / "candidate.onnx"
    quantize_ort_dynamic(bundle_dir / "model.onnx", candidate)
    before = (bundle_dir / "manifest.json").read_text()
    given = ["check-precisions", "--bundle", str(bundle_dir), "--data", str(synth_dir), "--int8-file", str(candidate)]
    main([*given, "--pairs", "8"])
    report = json.loads(capsys.readouterr().out)
    assert report["onnxruntime int8"]["file"] == str(candidate)
    assert report["onnxruntime int8"]["pairs"] == 8
    assert (bundle_dir / "manifest.json").read_text() == before
    with pytest.raises(SystemExit) as refused:
        main([*given, "--write"])
    assert refused.value.code == 2
    assert "cannot be written with --write" in capsys.readouterr().err
