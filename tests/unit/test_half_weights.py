"""Weights stored as float16, computed in float32 (export --half-weights): the graph computes exactly
what the rounded torch model does, at half the file, and the tools that read weights see float32."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from onnx import TensorProto, numpy_helper

from model_export.config import tiny
from model_export.export import export_bundle, export_onnx
from model_export.from_onnx import load_bundle_model, parity_with_onnx
from model_export.half_weights import expand_half, float32_path, has_half_weights, round_to_half, store_half
from model_export.model import ViTaPEs
from model_export.quantize import quantize_ort_dynamic
from model_export.training.inputs import specs_for

pytestmark = pytest.mark.torch  # imports torch (the model, the exporter)


def _trained_like() -> ViTaPEs:
    """A tiny model whose every parameter is distinct, as after training (test_transfer.py says why)."""
    torch.manual_seed(0)
    model = ViTaPEs(tiny())
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    return model.eval()


def _meta(model: ViTaPEs) -> dict:
    specs = specs_for(model.cfg)
    labels = {
        "category": [f"class{i}" for i in range(20)],
        "hardness": ["hard", "soft"],
        "texture": ["smooth", "rough"],
    }
    return {"labels": labels, "inputs": {"visual": specs[0].__dict__, "tactile": specs[1].__dict__}, "data": "random"}


@pytest.fixture(scope="module")
def half_bundle(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, ViTaPEs, dict]:
    """(bundle exported with half weights, the rounded torch model it came from, the export report)."""
    model = _trained_like()
    out = tmp_path_factory.mktemp("bundles") / "tiny-half"
    _, report = export_bundle(model, _meta(model), out, name="tiny-half", version="0.0.1", half_weights=True)
    return out, model, report


def _run(path: Path, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    feeds = {name: rng.standard_normal((3, 3, 32, 32), dtype=np.float32) for name in ("visual", "tactile")}
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, feeds)


def test_rounding_moves_weights_to_float16_values_only() -> None:
    model = _trained_like()
    before = copy.deepcopy(model.state_dict())
    worst = round_to_half(model)
    assert 0 < worst < 1e-3
    for name, value in model.state_dict().items():
        if value.numel() >= 1024:
            assert torch.equal(value, value.half().float()), name
        else:  # biases, norms, the CLS token: left as they were
            assert torch.equal(value, before[name]), name


def test_the_half_file_is_the_rounded_model_at_about_half_the_size(
    half_bundle: tuple[Path, ViTaPEs, dict], tmp_path: Path
) -> None:
    bundle, rounded, report = half_bundle
    half = onnx.load(str(bundle / "model.onnx"))
    assert has_half_weights(half)
    assert report["half_weights"]["tensors_half"] > 0
    assert report["half_weights"]["bytes_float32"] == 0
    assert max(report["parity_max_abs"].values()) <= 1e-4  # the exporter's own check, against the rounded model
    plain = tmp_path / "plain.onnx"
    export_onnx(rounded, plain)  # the same rounded model exported as float32
    # 0.61 here, where small tensors and the graph weigh more; 0.50 for the shipped Minimal model
    assert (bundle / "model.onnx").stat().st_size < 0.7 * plain.stat().st_size
    for got, want in zip(_run(bundle / "model.onnx"), _run(plain), strict=True):
        np.testing.assert_array_equal(got, want)  # the Cast is exact: bit for bit the same answers


def test_expanding_gives_back_the_float32_graph(half_bundle: tuple[Path, ViTaPEs, dict], tmp_path: Path) -> None:
    bundle, rounded, _ = half_bundle
    plain = tmp_path / "plain.onnx"
    export_onnx(rounded, plain)
    expanded = expand_half(onnx.load(str(bundle / "model.onnx")))
    assert not has_half_weights(expanded)
    assert all(t.data_type != TensorProto.FLOAT16 for t in expanded.graph.initializer)
    want = {t.name: numpy_helper.to_array(t) for t in onnx.load(str(plain)).graph.initializer}
    got = {t.name: numpy_helper.to_array(t) for t in expanded.graph.initializer}
    assert got.keys() == want.keys()
    for name in want:
        np.testing.assert_array_equal(got[name], want[name], err_msg=name)
    with float32_path(bundle / "model.onnx") as path:
        assert path != bundle / "model.onnx"
        assert not has_half_weights(onnx.load(str(path)))
    with float32_path(plain) as path:
        assert path == plain  # a float32 model is used as it is


def test_a_half_bundle_loads_back_into_torch(half_bundle: tuple[Path, ViTaPEs, dict]) -> None:
    bundle, rounded, _ = half_bundle
    model, _ = load_bundle_model(bundle)
    assert parity_with_onnx(model, bundle / "model.onnx") <= 1e-4
    for name, value in rounded.state_dict().items():
        torch.testing.assert_close(model.state_dict()[name], value, rtol=0, atol=0)


def test_the_dynamic_quantiser_finds_the_half_weights(half_bundle: tuple[Path, ViTaPEs, dict], tmp_path: Path) -> None:
    """ONNX Runtime quantises MatMuls whose weight is an initializer: behind a Cast it would find none."""
    bundle, _, _ = half_bundle
    quantize_ort_dynamic(bundle / "model.onnx", tmp_path / "int8.onnx")
    ops = {n.op_type for n in onnx.load(str(tmp_path / "int8.onnx")).graph.node}
    assert "MatMulInteger" in ops, ops


def test_store_half_keeps_a_tensor_float16_cannot_hold(tmp_path: Path) -> None:
    model = _trained_like()  # not rounded: no weight is exactly a float16 value
    path = tmp_path / "model.onnx"
    export_onnx(model, path)
    report = store_half(path)
    assert report["tensors_half"] == 0
    assert report["bytes_float32"] > 0
    assert not has_half_weights(onnx.load(str(path)))


def test_onnx_runtime_folds_the_casts_when_it_loads(half_bundle: tuple[Path, ViTaPEs, dict], tmp_path: Path) -> None:
    """Why the half file runs at float32 speed: after loading, no Cast and no float16 weight is left."""
    bundle, _, _ = half_bundle
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC  # constant folding
    options.optimized_model_filepath = str(tmp_path / "loaded.onnx")
    ort.InferenceSession(str(bundle / "model.onnx"), options, providers=["CPUExecutionProvider"])
    loaded = onnx.load(str(tmp_path / "loaded.onnx"))
    assert not [n for n in loaded.graph.node if n.op_type == "Cast"]
    assert all(t.data_type != TensorProto.FLOAT16 for t in loaded.graph.initializer)
