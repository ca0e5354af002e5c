"""vitapes_bundle.bundle refuses every kind of broken bundle with a message naming the file and field."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from service.errors import BundleError
from vitapes_bundle.bundle import gate_failures, load_bundle, sha256_of


@pytest.fixture
def bundle_copy(tiny_bundle: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "b"
    shutil.copytree(tiny_bundle, dst)
    return dst


def edit_manifest(folder: Path, edit) -> None:  # type: ignore[no-untyped-def]
    path = folder / "manifest.json"
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def refresh_sums(folder: Path) -> None:
    edit_manifest(
        folder,
        lambda m: m["files"].update({n: {"sha256": sha256_of(folder / n)} for n in ("model.onnx", "references.npz")}),
    )


def test_a_good_bundle_loads(tiny_bundle: Path) -> None:
    b = load_bundle(tiny_bundle)
    assert b.name == "tiny-test"
    assert b.embedding_dim == 32
    assert b.visual_spec.size == (32, 32)
    assert len(b.references.ids) == len(b.references.labels) == len(b.references.embeddings) > 0
    assert "files" not in b.public_info()


def test_missing_manifest(tmp_path: Path) -> None:
    with pytest.raises(BundleError, match="manifest.json: not found"):
        load_bundle(tmp_path)


def test_wrong_sha256_names_the_file(bundle_copy: Path) -> None:
    with (bundle_copy / "model.onnx").open("ab") as f:
        f.write(b"\0")
    wanted = r"model\.onnx: sha256 .* does not match manifest.json 'files.model.onnx.sha256'"
    with pytest.raises(BundleError, match=wanted):
        load_bundle(bundle_copy)


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda m: m.pop("outputs"), "outputs"),
        (lambda m: m["inputs"]["visual"].pop("mean"), "inputs.visual.mean"),
        (lambda m: m.update(format="vitapes-bundle/2"), "format"),
        (lambda m: m["architecture"].update(embed_dim=-1), "architecture.embed_dim"),
        (lambda m: m["files"]["model.onnx"].update(sha256="xyz"), "files.model.onnx.sha256"),
    ],
)
def test_schema_errors_name_the_field(bundle_copy: Path, edit, field: str) -> None:  # type: ignore[no-untyped-def]
    edit_manifest(bundle_copy, edit)
    with pytest.raises(BundleError, match=f"manifest.json: field '{field}'"):
        load_bundle(bundle_copy)


def test_missing_listed_file(bundle_copy: Path) -> None:
    (bundle_copy / "references.npz").unlink()
    with pytest.raises(BundleError, match="references.npz: listed in manifest.json 'files' but not found"):
        load_bundle(bundle_copy)


def test_onnx_name_mismatch(bundle_copy: Path) -> None:
    edit_manifest(bundle_copy, lambda m: m["inputs"]["tactile"].update(onnx_name="touch"))
    with pytest.raises(BundleError, match="has no input 'touch'.*inputs.tactile.onnx_name"):
        load_bundle(bundle_copy)


def test_head_size_mismatch(bundle_copy: Path) -> None:
    edit_manifest(bundle_copy, lambda m: m["outputs"]["heads"][1].update(labels=["a", "b", "c"]))
    with pytest.raises(BundleError, match="hardness_logits.*implies \\[batch, 3\\]"):
        load_bundle(bundle_copy)


def test_input_size_mismatch(bundle_copy: Path) -> None:
    edit_manifest(bundle_copy, lambda m: m["inputs"]["visual"].update(size=[64, 64]))
    with pytest.raises(BundleError, match="input 'visual' has shape .*inputs.visual.size"):
        load_bundle(bundle_copy)


def test_references_must_load_without_pickle(bundle_copy: Path) -> None:
    np.savez(
        bundle_copy / "references.npz",
        embeddings=np.ones((1, 32), np.float32) / np.sqrt(32),
        ids=np.array([{"a": 1}], dtype=object),
        labels=np.array(["x"]),
    )
    refresh_sums(bundle_copy)
    with pytest.raises(BundleError, match="allow_pickle=False"):
        load_bundle(bundle_copy)


def test_references_wrong_dim_or_unnormalised(bundle_copy: Path) -> None:
    np.savez(
        bundle_copy / "references.npz",
        embeddings=np.ones((2, 16), np.float32),
        ids=np.array(["a", "b"]),
        labels=np.array(["x", "y"]),
    )
    refresh_sums(bundle_copy)
    with pytest.raises(BundleError, match=r"'embeddings' is float32 \(2, 16\); want float32 \[R, 32\]"):
        load_bundle(bundle_copy)
    np.savez(
        bundle_copy / "references.npz",
        embeddings=np.ones((2, 32), np.float32),
        ids=np.array(["a", "b"]),
        labels=np.array(["x", "y"]),
    )
    refresh_sums(bundle_copy)
    with pytest.raises(BundleError, match="L2-normalised"):
        load_bundle(bundle_copy)


CHECK = {
    "pairs": 40,
    "data": "test split",
    "top1_agreement": {"category": 1.0},
    "min_cosine": 0.999,
    "accuracy": {"category": 0.9},
    "full_decode_accuracy": {"category": 0.9},
}


@pytest.mark.parametrize(
    ("preprocess", "message"),
    [
        ({"decode": "jpeg-dct-scaled"}, "needs 'decode_check'"),
        ({"decode": "jpeg-dct-scaled", "decode_check": {**CHECK, "min_cosine": 0.9}}, "misses the accuracy gate"),
        (
            {"decode": "jpeg-dct-scaled", "decode_check": {**CHECK, "accuracy": {"category": 0.8}}},
            "points below full decoding",
        ),
        ({"decode": "half"}, "preprocess.decode"),
        ({"resize": "cv2.INTER_LINEAR"}, "needs 'decode_check'"),
        # a check of the scaled decode alone (what older checks measured) does not cover a bilinear resize
        (
            {"decode": "jpeg-dct-scaled", "resize": "cv2.INTER_LINEAR", "decode_check": CHECK},
            "'decode_check' measured decode 'jpeg-dct-scaled' with resize 'cv2.INTER_AREA'",
        ),
        ({"resize": "cv2.INTER_CUBIC"}, "preprocess.resize"),
    ],
)
def test_scaled_decoding_needs_a_passing_check(bundle_copy: Path, preprocess: dict, message: str) -> None:  # type: ignore[type-arg]
    edit_manifest(bundle_copy, lambda m: m["preprocess"].update(preprocess))
    with pytest.raises(BundleError, match=message):
        load_bundle(bundle_copy)


def test_a_checked_scaled_decode_reaches_the_input_specs(bundle_copy: Path) -> None:
    assert load_bundle(bundle_copy).tactile_spec.decode == "full"  # the default for older manifests
    edit_manifest(bundle_copy, lambda m: m["preprocess"].update(decode="jpeg-dct-scaled", decode_check=CHECK))
    bundle = load_bundle(bundle_copy)
    assert bundle.visual_spec.decode == bundle.tactile_spec.decode == "jpeg-dct-scaled"
    assert bundle.visual_spec.resize == bundle.tactile_spec.resize == "cv2.INTER_AREA"


def test_a_checked_bilinear_resize_reaches_the_input_specs(bundle_copy: Path) -> None:
    check = {**CHECK, "decode": "full", "resize": "cv2.INTER_LINEAR"}
    edit_manifest(bundle_copy, lambda m: m["preprocess"].update(resize="cv2.INTER_LINEAR", decode_check=check))
    bundle = load_bundle(bundle_copy)
    assert (bundle.tactile_spec.decode, bundle.tactile_spec.resize) == ("full", "cv2.INTER_LINEAR")


@pytest.mark.parametrize(
    ("fp32", "int8", "passes"),
    [(0.900, 0.895, True), (0.9, 0.89, False), (0.934, 0.932, True), (0.5, 0.4949, False)],
)
def test_the_accuracy_gate_takes_a_drop_of_exactly_its_limit(fp32: float, int8: float, passes: bool) -> None:
    """One pair in 200 is 0.5 points, the gate's limit; in floats 0.900 - 0.895 is a hair more."""
    agreement, accuracy, reference = {"category": 1.0}, {"category": int8}, {"category": fp32}
    assert (gate_failures(agreement, 1.0, accuracy, reference, "fp32") == []) is passes
