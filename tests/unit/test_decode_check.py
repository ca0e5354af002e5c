"""`model_export decode-check`: a faster decoding measured against the training's, declared only on a pass."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from model_export.data.tag import read_split
from model_export.decode_check import decode_check
from vitapes_bundle.bundle import load_bundle


def test_the_check_is_measured_and_declared_only_when_it_passes(
    tiny_bundle: Path, synth_dir: Path, tmp_path: Path
) -> None:
    bundle = tmp_path / "b"
    shutil.copytree(tiny_bundle, bundle)
    before = (bundle / "manifest.json").read_text()
    dry = decode_check(bundle, synth_dir)
    assert dry["check"]["pairs"] == len(read_split(synth_dir, "test"))
    assert not dry["applied"]
    assert (bundle / "manifest.json").read_text() == before  # no --apply: nothing written
    assert 0.9 < dry["check"]["min_cosine"] <= 1.0  # 640x480 frames decoded at 1/8 for a 32x32 input

    report = decode_check(bundle, synth_dir, apply=True)
    assert report["applied"] == (not report["failures"])
    manifest = json.loads((bundle / "manifest.json").read_text())
    want = "jpeg-dct-scaled" if report["applied"] else "full"
    assert manifest["preprocess"].get("decode", "full") == want
    assert load_bundle(bundle).tactile_spec.decode == want


def test_a_bilinear_resize_is_checked_and_declared_with_the_decode(
    tiny_bundle: Path, synth_dir: Path, tmp_path: Path
) -> None:
    bundle = tmp_path / "b"
    shutil.copytree(tiny_bundle, bundle)
    report = decode_check(bundle, synth_dir, decode="full", resize="cv2.INTER_LINEAR", apply=True)
    assert (report["check"]["decode"], report["check"]["resize"]) == ("full", "cv2.INTER_LINEAR")
    assert report["check"]["min_cosine"] < 1.0  # another filter: the embeddings moved, a little or more
    spec = load_bundle(bundle).tactile_spec
    assert report["applied"] == (not report["failures"])
    assert spec.resize == ("cv2.INTER_LINEAR" if report["applied"] else "cv2.INTER_AREA")
