"""Difference frames: a tactile frame minus its sensor's no-contact frame, from training to the bundle."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from model_export.synth import real_frames, write_no_contact_frame
from service.errors import BundleError, UnknownSensor
from vitapes_bundle.bundle import Bundle, load_bundle, sha256_of
from vitapes_bundle.preprocess import InputSpec, load_rgb, normalise_batch, preprocess_image
from vitapes_bundle.sensors import frames_in

pytestmark = pytest.mark.torch  # imports torch (the model, the exporter)

SPEC = InputSpec((32, 32), (0.01, -0.02, 0.0), (0.05, 0.04, 0.06))


def _frame(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (32, 32, 3), dtype=np.uint8)


def test_a_reference_is_subtracted_before_normalising() -> None:
    frame, reference = _frame(0), _frame(1)
    got = normalise_batch(frame[None], SPEC.with_reference(reference))[0]
    diff = (frame.astype(np.float64) - reference) / 255.0
    want = ((diff - np.array(SPEC.mean)) / np.array(SPEC.std)).transpose(2, 0, 1)
    np.testing.assert_allclose(got, want, atol=2e-5)
    # the frame itself, not a wrapped uint8 difference: negative differences stay negative
    assert (got < 0).any()
    assert (normalise_batch(frame[None], SPEC)[0] != got).any()


def test_a_reference_must_be_the_input_size() -> None:
    with pytest.raises(ValueError, match="32x32x3 uint8"):
        SPEC.with_reference(np.zeros((16, 32, 3), np.uint8))


def test_the_no_contact_frame_is_taxims_and_cancels_its_own_background(tmp_path: Path) -> None:
    write_no_contact_frame("gelsight_mini", tmp_path / "mini.png")
    assert (cv2.imread(str(tmp_path / "mini.png")) == real_frames("gelsight_mini")[0]).all()
    spec = InputSpec((224, 224), (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    reference = load_rgb((tmp_path / "mini.png").read_bytes(), spec)
    blank = preprocess_image((tmp_path / "mini.png").read_bytes(), spec.with_reference(reference))
    assert np.abs(blank).max() == 0.0


@pytest.fixture
def reference_bundle(tiny_reference_bundle: Path, tmp_path: Path) -> Path:
    out = tmp_path / "b"
    shutil.copytree(tiny_reference_bundle, out)
    return out


def test_a_bundle_serves_each_sensor_against_its_own_frame(reference_bundle: Path) -> None:
    bundle = load_bundle(reference_bundle)
    assert bundle.sensors == ("gelsight", "gelsight_mini")
    mini = bundle.tactile_spec_for("gelsight_mini")
    assert mini.reference is not None
    assert bundle.tactile_spec.reference is not None
    assert not np.array_equal(mini.reference, bundle.tactile_spec.reference)
    assert np.array_equal(bundle.tactile_spec_for(None).reference, bundle.tactile_spec.reference)  # type: ignore[arg-type]
    with pytest.raises(UnknownSensor, match="unknown sensor 'digit'.*gelsight, gelsight_mini.*VITAPES_SENSOR_FRAMES"):
        bundle.tactile_spec_for("digit")


def test_a_bundle_without_frames_refuses_a_sensor(tiny_bundle: Path) -> None:
    bundle = load_bundle(tiny_bundle)
    assert bundle.sensors == ()
    assert bundle.tactile_spec.reference is None
    with pytest.raises(UnknownSensor, match="takes tactile frames as they are"):
        bundle.tactile_spec_for("gelsight")


def _edit(folder: Path, edit) -> None:  # type: ignore[no-untyped-def]
    manifest = json.loads((folder / "manifest.json").read_text())
    edit(manifest)
    (folder / "manifest.json").write_text(json.dumps(manifest))


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda m: m["files"].pop("sensors/gelsight_mini.png"), "frames.gelsight_mini' .* not listed in 'files'"),
        (
            lambda m: m["preprocess"]["tactile_reference"].update(trained_on="digit"),
            "'trained_on' 'digit' has no entry",
        ),
        (lambda m: m["preprocess"]["tactile_reference"]["frames"].update({"a b": "x.png"}), "must match"),
    ],
)
def test_a_broken_reference_entry_names_the_field(reference_bundle: Path, edit, message: str) -> None:  # type: ignore[no-untyped-def]
    _edit(reference_bundle, edit)
    with pytest.raises(BundleError, match=message):
        load_bundle(reference_bundle)


def test_a_frame_that_is_not_an_image_is_refused(reference_bundle: Path) -> None:
    (reference_bundle / "sensors" / "gelsight_mini.png").write_bytes(b"not an image")
    _edit(
        reference_bundle,
        lambda m: m["files"].update(
            {"sensors/gelsight_mini.png": {"sha256": sha256_of(reference_bundle / "sensors" / "gelsight_mini.png")}}
        ),
    )
    with pytest.raises(BundleError, match="gelsight_mini.png: not a usable sensor frame"):
        load_bundle(reference_bundle)


def test_a_frames_folder_adds_and_replaces_sensors(reference_bundle: Path, tmp_path: Path) -> None:
    folder = tmp_path / "frames"
    write_no_contact_frame("gelsight_mini", folder / "digit-7.png")
    write_no_contact_frame("gelsight_mini", folder / "gelsight.png")  # this unit's own "gelsight" frame
    (folder / "notes.txt").write_text("ignored: not a frame")
    bundle = load_bundle(reference_bundle).with_sensor_frames(folder)
    assert bundle.sensors == ("digit-7", "gelsight", "gelsight_mini")
    assert np.array_equal(bundle.tactile_spec.reference, bundle.tactile_spec_for("gelsight_mini").reference)  # type: ignore[arg-type]
    with pytest.raises(BundleError, match="takes tactile frames as they are"):
        _without_reference(reference_bundle, tmp_path).with_sensor_frames(folder)
    with pytest.raises(BundleError, match="holds no .png or .jpg"):
        frames_in(tmp_path, SPEC)


def _without_reference(bundle_dir: Path, tmp_path: Path) -> Bundle:
    out = tmp_path / "plain"
    shutil.copytree(bundle_dir, out)
    _edit(out, lambda m: m["preprocess"].pop("tactile_reference"))
    return load_bundle(out)


def test_training_on_difference_frames_exports_a_bundle_with_its_frames(synth_dir: Path, tmp_path: Path) -> None:
    from model_export.config import tiny
    from model_export.export import copy_sensor_frames, export_bundle
    from model_export.training.checkpoints import load_checkpoint
    from model_export.training.loop import train
    from model_export.training.options import TrainConfig

    write_no_contact_frame("gelsight", tmp_path / "gelsight.png")
    write_no_contact_frame("gelsight_mini", tmp_path / "mini.png")
    opts = TrainConfig(
        data=synth_dir,
        out=tmp_path / "run",
        steps=2,
        batch_size=4,
        warmup_steps=1,
        save_every=1,
        progress=False,
        tactile_reference=tmp_path / "gelsight.png",
        sensor_aug=0.5,
    )
    final = train(tiny(), opts)
    model, meta = load_checkpoint(final.with_suffix(".safetensors"))
    tactile = meta["inputs"]["tactile"]
    assert tactile["reference_sensor"] == "gelsight"  # synth.json names the data's sensor
    assert abs(tactile["mean"][0]) < 0.1
    assert 0 < tactile["std"][0] < 0.2
    out = tmp_path / "bundle"
    frames = copy_sensor_frames(meta, final.parent, {"gelsight_mini": tmp_path / "mini.png"}, out)
    bundle, _ = export_bundle(model, meta, out, name="diff", version="0.1.0", sensor_frames=frames)
    assert bundle.manifest.preprocess.tactile_reference is not None
    assert bundle.manifest.preprocess.tactile_reference.trained_on == "gelsight"
    assert bundle.sensors == ("gelsight", "gelsight_mini")
    assert (out / "sensors" / "gelsight.png").read_bytes() == (tmp_path / "gelsight.png").read_bytes()
    with pytest.raises(ValueError, match="that is the training sensor"):
        copy_sensor_frames(meta, final.parent, {"gelsight": tmp_path / "mini.png"}, tmp_path / "other")


def test_reference_augment_varies_the_colour_response_only_for_chosen_frames() -> None:
    from model_export.training.augment import reference_augment

    t = torch.from_numpy(normalise_batch(np.stack([_frame(i) for i in range(8)]), SPEC.with_reference(_frame(9))))
    gen = torch.Generator().manual_seed(0)
    assert torch.equal(reference_augment(t, SPEC, gen, p=0.0), t)
    out = reference_augment(t, SPEC, gen, p=1.0)
    assert out.shape == t.shape
    assert torch.isfinite(out).all()
    assert all(not torch.allclose(out[i], t[i]) for i in range(8))
