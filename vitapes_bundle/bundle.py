"""The model bundle (format "vitapes-bundle/1"): load and verify it, and the `Bundle` that describes it.

A bundle folder holds manifest.json, model.onnx, references.npz and MODEL_CARD.md, and, for a model
fed difference frames, sensors/<name>.png: each sensor's no-contact frame (vitapes_bundle/sensors.py).
Loading checks the manifest's schema, the sha256 sum of every listed file, the ONNX graph's input
and output names and shapes against the manifest, the reference gallery's arrays and the sensor
frames. Any mismatch raises BundleError with a message naming the file and the field. The exporter
and the service both call this.

The format's parts live in their own modules: the manifest's schema (manifest.py), the precisions
and their accuracy gate (precisions.py), manifest.json on disk and the sums of its files (files.py),
the manifest against the ONNX graphs (graph.py) and the reference gallery (references.py). This
module re-exports their names, so `from vitapes_bundle.bundle import ...` reaches all of them.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vitapes_bundle.errors import BundleError, UnknownSensor
from vitapes_bundle.files import read_manifest, sha256_of, verify_files, write_manifest
from vitapes_bundle.graph import verify_inputs, verify_onnx
from vitapes_bundle.manifest import (
    FORMAT,
    MANIFEST,
    REQUIRED_FILES,
    ArchitectureSpec,
    EmbeddingOutput,
    FileEntry,
    HeadOutput,
    InputEntry,
    Inputs,
    Manifest,
    Outputs,
    Preprocess,
    TactileReference,
    Training,
)
from vitapes_bundle.precisions import (
    FLOAT_SLACK,
    GATE,
    DecodeCheck,
    Gate,
    PrecisionCheck,
    PrecisionEntry,
    gate_failures,
)
from vitapes_bundle.preprocess import InputSpec
from vitapes_bundle.references import References, load_references
from vitapes_bundle.sensors import frames_in, load_frame
from vitapes_bundle.signature import Signature, Tensor

__all__ = [
    # this module
    "Bundle",
    "load_bundle",
    "load_sensor_frames",
    # vitapes_bundle.manifest
    "FORMAT",
    "MANIFEST",
    "REQUIRED_FILES",
    "ArchitectureSpec",
    "EmbeddingOutput",
    "FileEntry",
    "HeadOutput",
    "InputEntry",
    "Inputs",
    "Manifest",
    "Outputs",
    "Preprocess",
    "TactileReference",
    "Training",
    # vitapes_bundle.precisions
    "FLOAT_SLACK",
    "GATE",
    "DecodeCheck",
    "Gate",
    "PrecisionCheck",
    "PrecisionEntry",
    "gate_failures",
    # vitapes_bundle.files
    "read_manifest",
    "sha256_of",
    "verify_files",
    "write_manifest",
    # vitapes_bundle.graph
    "verify_inputs",
    "verify_onnx",
    # vitapes_bundle.references
    "References",
    "load_references",
]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Bundle:
    path: Path
    manifest: Manifest
    references: References
    # Each sensor's no-contact frame at the tactile input size (vitapes_bundle/sensors.py); empty for a
    # bundle fed the frames themselves.
    sensor_frames: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.manifest.name

    @property
    def model_path(self) -> Path:
        return self.path / "model.onnx"

    def file_for(self, precision: str, runtime: str | None = None) -> Path:
        """The model file a runtime serves a precision from: int8 has its own (a runtime's check may
        name another); bf16/fp16 are runtime modes of model.onnx."""
        entry = self.manifest.precisions.get(precision)
        if entry is None:
            return self.model_path
        check = self.check(runtime, precision) if runtime else None
        return self.path / (check.file if check and check.file else entry.file)

    @property
    def model_files(self) -> list[str]:
        """model.onnx and every precision's model files."""
        return self.manifest.model_files()

    def check(self, runtime: str, precision: str) -> PrecisionCheck | None:
        entry = self.manifest.precisions.get(precision)
        return next((c for c in entry.checks if c.runtime == runtime), None) if entry else None

    def verified(self, runtime: str, precision: str) -> bool:
        """Measured and within the accuracy gate (ONNX Runtime fp32 is the reference itself)."""
        if (runtime, precision) == ("onnxruntime", "fp32"):
            return True
        found = self.check(runtime, precision)
        return found is not None and not found.failures()

    @property
    def signature(self) -> Signature:
        m = self.manifest
        visual, tactile = m.inputs.visual, m.inputs.tactile
        inputs = {
            "visual": Tensor(visual.onnx_name, (3, *visual.size)),
            "tactile": Tensor(tactile.onnx_name, (m.architecture.tactile_channels, *tactile.size)),
        }
        outputs = (
            Tensor(m.outputs.embedding.onnx_name, (m.outputs.embedding.dim,)),
            *(Tensor(h.onnx_name, (len(h.labels),)) for h in m.outputs.heads),
        )
        return Signature(inputs, outputs)

    @property
    def visual_spec(self) -> InputSpec:
        return _spec(self.manifest.inputs.visual, self.manifest.preprocess)

    @property
    def tactile_spec(self) -> InputSpec:
        """The tactile spec of the sensor training used (with its no-contact frame, if any)."""
        return self.tactile_spec_for(None)

    def tactile_spec_for(self, sensor: str | None) -> InputSpec:
        """The tactile spec for frames from `sensor` (None: the training sensor). Raises UnknownSensor
        for a name the bundle holds no frame for, or any name when the model takes no sensor frames."""
        spec = _spec(self.manifest.inputs.tactile, self.manifest.preprocess)
        reference = self.manifest.preprocess.tactile_reference
        if reference is None:
            if sensor is not None:
                raise UnknownSensor(
                    f"sensor {sensor!r}: this model takes tactile frames as they are "
                    "(no 'preprocess.tactile_reference'); leave 'sensor' out"
                )
            return spec
        name = reference.trained_on if sensor is None else sensor
        if name not in self.sensor_frames:
            raise UnknownSensor(
                f"unknown sensor {name!r}: this model holds no-contact frames for "
                f"{', '.join(sorted(self.sensor_frames))}; add yours as <name>.png to the "
                "folder VITAPES_SENSOR_FRAMES names"
            )
        return spec.with_reference(self.sensor_frames[name])

    @property
    def sensors(self) -> tuple[str, ...]:
        """The sensors whose no-contact frames the bundle (and VITAPES_SENSOR_FRAMES) holds."""
        return tuple(sorted(self.sensor_frames))

    def with_sensor_frames(self, folder: Path | None) -> Bundle:
        """This bundle with the frames in `folder` (VITAPES_SENSOR_FRAMES) added or replacing its own."""
        if folder is None:
            return self
        if self.manifest.preprocess.tactile_reference is None:
            raise BundleError(
                f"VITAPES_SENSOR_FRAMES={folder}: model {self.name} takes tactile frames as they "
                "are (no 'preprocess.tactile_reference'); unset it"
            )
        extra = frames_in(folder, self.tactile_spec_for(None))
        for name in sorted(extra.keys() & self.sensor_frames.keys()):
            logger.info("sensor %s: the no-contact frame in %s replaces the bundled one", name, folder)
        return dataclasses.replace(self, sensor_frames={**self.sensor_frames, **extra})

    @property
    def tactile_b_spec(self) -> InputSpec | None:
        entry = self.manifest.inputs.tactile_b
        return _spec(entry, self.manifest.preprocess) if entry is not None else None

    @property
    def pair_fields(self) -> tuple[str, ...]:
        """The image fields of a pair this bundle needs: visual, tactile[, tactile_b]."""
        return self.manifest.inputs.pair_fields

    @property
    def embedding_dim(self) -> int:
        return self.manifest.outputs.embedding.dim

    def public_info(self) -> dict[str, Any]:
        """What GET /model shows: everything but file sums."""
        info = self.manifest.model_dump(mode="json")
        info.pop("files", None)
        if info.get("provenance") is None:  # a bundle from before provenance: no empty key
            info.pop("provenance", None)
        return info


def _spec(entry: InputEntry, preprocess: Preprocess) -> InputSpec:
    return InputSpec(entry.size, entry.mean, entry.std, preprocess.decode, preprocess.resize)


def load_bundle(folder: str | Path) -> Bundle:
    """Read and verify a bundle; raises BundleError naming the file and field at fault."""
    folder = Path(folder)
    manifest = read_manifest(folder)
    verify_inputs(folder, manifest)
    verify_files(folder, manifest)
    for model_file in manifest.model_files():
        verify_onnx(folder / model_file, manifest)
    refs = load_references(folder / "references.npz", manifest.outputs.embedding.dim)
    frames = load_sensor_frames(folder, manifest)
    logger.info(
        "bundle %s %s verified (%d references, sensor frames: %s)",
        manifest.name,
        manifest.version,
        len(refs.ids),
        ", ".join(frames) or "none",
    )
    return Bundle(folder, manifest, refs, frames)


def load_sensor_frames(folder: Path, manifest: Manifest) -> dict[str, np.ndarray]:
    """Each listed no-contact frame, decoded and resized as the tactile frames will be."""
    reference = manifest.preprocess.tactile_reference
    if reference is None:
        return {}
    spec = _spec(manifest.inputs.tactile, manifest.preprocess)
    return {name: load_frame(folder / file, spec) for name, file in reference.frames.items()}
