"""service.engines.selection: auto takes the first verified combination that runs here; explicit
choices are honoured or refused with a reason; the deprecated VITAPES_VARIANT still works."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import pytest

from service.engines import selection
from service.engines.selection import choose
from service.settings import Settings
from vitapes_bundle.bundle import Bundle, PrecisionCheck, PrecisionEntry, load_bundle


def check(runtime: str, agreement: float = 1.0, cosine: float = 0.999, drop: float = 0.0) -> PrecisionCheck:
    return PrecisionCheck(
        runtime=runtime,
        pairs=500,
        data="test",
        top1_agreement={"category": agreement},  # type: ignore[arg-type]
        min_cosine=cosine,
        accuracy={"category": 0.9 - drop},
        fp32_accuracy={"category": 0.9},
    )


def with_precisions(bundle: Bundle, **entries: Any) -> Bundle:
    manifest = bundle.manifest.model_copy(update={"precisions": entries})
    return dataclasses.replace(bundle, manifest=manifest)


@pytest.fixture
def bundle(tiny_bundle: Path) -> Bundle:
    return load_bundle(tiny_bundle)


@pytest.fixture(autouse=True)
def cpu_with_amx(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(selection, "cpu_flags", lambda: {"avx512f", "avx512_vnni", "amx_int8", "amx_bf16"})
    monkeypatch.setattr(selection, "_gpu_available", lambda _: False)


def settings(**kw: Any) -> Settings:
    return Settings(**kw)


def test_auto_without_verified_precisions_serves_onnxruntime_fp32(bundle: Bundle) -> None:
    choice = choose(settings(), bundle)
    assert (choice.runtime, choice.precision, choice.verified) == ("onnxruntime", "fp32", True)
    assert choice.model_path == bundle.model_path
    assert "openvino int8: the bundle has no int8 model" in choice.reason
    assert "openvino bf16: the bundle does not mark openvino bf16 as verified" in choice.reason


def test_auto_takes_the_fastest_verified(bundle: Bundle) -> None:
    b = with_precisions(
        bundle,
        int8=PrecisionEntry(file="model.int8.onnx", method="m", checks=[check("openvino"), check("onnxruntime")]),
    )
    choice = choose(settings(), b)
    assert (choice.runtime, choice.precision) == ("openvino", "int8")
    assert choice.model_path == b.path / "model.int8.onnx"


@pytest.mark.parametrize(
    ("failing", "says"),
    [
        ({"agreement": 0.98}, "category top-1 agreement"),
        ({"cosine": 0.95}, "min embedding cosine"),
        ({"drop": 0.01}, "points below fp32"),
    ],
)
def test_a_precision_that_misses_the_gate_is_not_chosen(bundle: Bundle, failing: dict[str, float], says: str) -> None:
    bad = check("openvino", **failing)
    assert any(says in f for f in bad.failures())
    b = with_precisions(
        bundle,
        int8=PrecisionEntry(file="model.int8.onnx", method="m", checks=[bad]),
        bf16=PrecisionEntry(file="model.onnx", method="m", checks=[check("openvino")]),
    )
    choice = choose(settings(), b)
    assert (choice.runtime, choice.precision) == ("openvino", "bf16")
    assert "does not mark openvino int8 as verified" in choice.reason


def test_auto_respects_a_pinned_runtime_or_precision(bundle: Bundle) -> None:
    b = with_precisions(
        bundle,
        int8=PrecisionEntry(file="model.int8.onnx", method="m", checks=[check("openvino"), check("onnxruntime")]),
    )
    assert choose(settings(runtime="onnxruntime"), b).precision == "int8"
    assert choose(settings(precision="fp32"), b).runtime == "onnxruntime"


AMX = {"avx2", "avx512f", "avx512_vnni", "amx_int8", "amx_bf16"}
VNNI_ONLY = {"avx2", "avx_vnni"}
AVX2_ONLY = {"avx2", "fma"}


@pytest.mark.parametrize(
    ("flags", "want"),
    [
        (AMX, ("openvino", "int8")),
        (VNNI_ONLY, ("openvino", "int8")),
        (AVX2_ONLY, ("onnxruntime", "int8")),
    ],
)
def test_the_ranking_follows_the_cpu_class(
    bundle: Bundle, monkeypatch: pytest.MonkeyPatch, flags: set[str], want: tuple[str, str]
) -> None:
    monkeypatch.setattr(selection, "cpu_flags", lambda: flags)
    b = with_precisions(
        bundle,
        int8=PrecisionEntry(file="model.int8.onnx", method="m", checks=[check("openvino"), check("onnxruntime")]),
        bf16=PrecisionEntry(file="model.onnx", method="m", checks=[check("openvino")]),
    )
    assert (choose(settings(), b).runtime, choose(settings(), b).precision) == want


def test_int8_runs_without_vnni_and_bf16_needs_its_instructions(
    bundle: Bundle, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(selection, "cpu_flags", lambda: AVX2_ONLY)
    b = with_precisions(
        bundle,
        int8=PrecisionEntry(file="model.int8.onnx", method="m", checks=[check("openvino")]),
        bf16=PrecisionEntry(file="model.onnx", method="m", checks=[check("openvino")]),
    )
    auto = choose(settings(), b)
    assert (auto.runtime, auto.precision) == ("onnxruntime", "fp32")  # ahead of openvino int8 on AVX2
    assert "int8 instructions" not in auto.reason
    assert "openvino bf16: this CPU has no bf16 instructions" in auto.reason
    pinned = choose(settings(precision="int8"), b)
    assert (pinned.runtime, pinned.precision, pinned.verified) == ("openvino", "int8", True)
    with pytest.raises(ValueError, match="no bf16 instructions"):
        choose(settings(precision="bf16"), b)


def test_impossible_explicit_choices_are_refused(bundle: Bundle) -> None:
    with pytest.raises(ValueError, match="onnxruntime has no bf16 path"):
        choose(settings(runtime="onnxruntime", precision="bf16"), bundle)
    with pytest.raises(ValueError, match="python -m model_export quantize"):
        choose(settings(runtime="openvino", precision="int8"), bundle)
    with pytest.raises(ValueError, match="TensorRT"):
        choose(settings(runtime="onnxruntime", precision="fp16"), bundle)


def test_an_unverified_explicit_choice_is_served_and_flagged(bundle: Bundle) -> None:
    choice = choose(settings(runtime="openvino", precision="bf16"), bundle)
    assert (choice.runtime, choice.precision, choice.verified) == ("openvino", "bf16", False)


def test_the_old_variant_setting_still_works(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("VITAPES_VARIANT", "int8")
    with pytest.warns(DeprecationWarning, match="VITAPES_PRECISION"):
        s = Settings()
    assert (s.runtime, s.precision) == ("onnxruntime", "int8")
    monkeypatch.setenv("VITAPES_PRECISION", "fp32")
    with pytest.warns(DeprecationWarning, match="VITAPES_PRECISION"):
        assert Settings().precision == "fp32"


def test_a_pinned_openvino_falls_back_to_its_fp32(bundle: Bundle) -> None:
    b = with_precisions(bundle, fp32=PrecisionEntry(file="model.onnx", method="m", checks=[check("openvino")]))
    choice = choose(settings(runtime="openvino"), b)
    assert (choice.runtime, choice.precision, choice.verified) == ("openvino", "fp32", True)


def test_a_runtime_serves_int8_from_the_file_its_check_names(bundle: Bundle) -> None:
    own = check("onnxruntime").model_copy(update={"file": "model.int8.ort-dynamic.onnx"})
    b = with_precisions(
        bundle, int8=PrecisionEntry(file="model.int8.onnx", method="m", checks=[check("openvino"), own])
    )
    ort = choose(settings(runtime="onnxruntime", precision="int8"), b)
    assert ort.model_path == b.path / "model.int8.ort-dynamic.onnx"
    assert choose(settings(runtime="openvino", precision="int8"), b).model_path == b.path / "model.int8.onnx"
    assert b.model_files == ["model.int8.onnx", "model.int8.ort-dynamic.onnx", "model.onnx"]


def test_the_ranking_and_the_refusals_come_from_the_engine_registry(bundle: Bundle) -> None:
    from service.engines import registry

    assert selection.ranking(AMX, gpu=False) == registry.RANKINGS["accelerated"]
    assert selection.ranking(AVX2_ONLY, gpu=False) == registry.RANKINGS["avx2"]
    assert selection.ranking(AVX2_ONLY, gpu=True) == registry.RANKINGS["gpu"]
    with pytest.raises(ValueError, match=r"openvino has no fp16 path on the CPU \(VITAPES_RUNTIME=onnxruntime"):
        choose(settings(runtime="openvino", precision="fp16"), bundle)
