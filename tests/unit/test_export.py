"""Export: a self-contained, checked ONNX file with a dynamic batch, equal to torch within 1e-4."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from model_export.config import tiny
from model_export.export import PARITY_TOLERANCE, export_onnx, parity
from model_export.model import ViTaPEs

pytestmark = pytest.mark.torch  # imports torch (the model, the exporter)


def test_export_is_checked_dynamic_and_matches_torch(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = ViTaPEs(tiny()).eval()
    path = tmp_path / "model.onnx"
    export_onnx(model, path)
    proto = onnx.load(str(path))
    onnx.checker.check_model(proto, full_check=True)
    assert max(o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")) >= 17
    assert [i.name for i in proto.graph.input] == ["visual", "tactile"]
    assert [o.name for o in proto.graph.output] == ["embedding", "category_logits", "hardness_logits", "texture_logits"]
    assert proto.graph.input[0].type.tensor_type.shape.dim[0].dim_param  # dynamic batch
    assert list(tmp_path.iterdir()) == [path]  # no external-data file
    diffs = parity(model, path, batches=(1, 3, 8))
    assert max(diffs.values()) <= PARITY_TOLERANCE, diffs


def test_batch_rows_are_independent_in_onnx(tmp_path: Path) -> None:
    torch.manual_seed(1)
    model = ViTaPEs(tiny()).eval()
    path = tmp_path / "model.onnx"
    export_onnx(model, path)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    x = np.random.default_rng(0).standard_normal((5, 3, 32, 32)).astype(np.float32)
    full = sess.run(["embedding"], {"visual": x, "tactile": x})[0]
    one = sess.run(["embedding"], {"visual": x[2:3], "tactile": x[2:3]})[0]
    np.testing.assert_allclose(full[2:3], one, atol=1e-5)


def test_bundle_manifest_is_complete(tiny_bundle: Path) -> None:
    m = json.loads((tiny_bundle / "manifest.json").read_text())
    assert m["format"] == "vitapes-bundle/1"
    assert m["preprocess"] == {
        "color": "RGB",
        "scale": "1/255",
        "resize": "cv2.INTER_AREA",
        "decode": "full",
        "decode_check": None,
        "tactile_reference": None,
    }
    assert [h["name"] for h in m["outputs"]["heads"]] == ["category", "hardness", "texture"]
    assert set(m["files"]) == {"model.onnx", "references.npz"}
    assert (tiny_bundle / "MODEL_CARD.md").exists()


def test_single_modality_bundle_keeps_both_inputs(tmp_path: Path) -> None:
    model = ViTaPEs(tiny(modalities="tactile")).eval()
    path = tmp_path / "model.onnx"
    export_onnx(model, path)
    assert [i.name for i in onnx.load(str(path)).graph.input] == ["visual", "tactile"]
    assert max(parity(model, path, batches=(2,)).values()) <= PARITY_TOLERANCE


def test_every_stem_exports_static_output_widths(tmp_path: Path) -> None:
    # With stem "none" the exporter left the embedding's width symbolic, and the service refuses
    # a bundle whose output shapes disagree with its manifest.
    for stem in ("none", "linear", "pe_after"):
        cfg = tiny(stem=stem)
        model = ViTaPEs(cfg).eval()
        path = tmp_path / f"{stem}.onnx"
        export_onnx(model, path)
        widths = {o.name: o.type.tensor_type.shape.dim[1].dim_value for o in onnx.load(str(path)).graph.output}
        assert widths["embedding"] == cfg.embed_dim, stem
        assert all(w > 0 for w in widths.values()), (stem, widths)
        assert max(parity(model, path, batches=(2,)).values()) <= PARITY_TOLERANCE
