"""The schema of manifest.json in the "vitapes-bundle/1" format: the pydantic models that both the
exporter (model_export, which writes the manifest through them) and the service (which reads it)
validate against, and the format's fixed names.

The models only describe; reading and writing the file and checking the files it lists are in
vitapes_bundle/files.py. The precisions' entries and checks, and the accuracy gate they are judged
on, are in vitapes_bundle/precisions.py.
"""

from __future__ import annotations

import re
from typing import Any, Literal

from pydantic import Field, model_validator

from vitapes_bundle.precisions import DecodeCheck, PrecisionEntry
from vitapes_bundle.schema import Schema
from vitapes_bundle.sensors import SENSOR_NAME_PATTERN

__all__ = [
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
    "Provenance",
    "TactileReference",
    "Training",
]

FORMAT = "vitapes-bundle/1"
MANIFEST = "manifest.json"
REQUIRED_FILES = ("model.onnx", "references.npz")  # besides the precisions' model files


class ArchitectureSpec(Schema):
    preset: str
    img_size: int = Field(gt=0)
    patch_size: int = Field(gt=0)
    embed_dim: int = Field(gt=0)
    depth: int = Field(gt=0)
    num_heads: int = Field(gt=0)
    stem_hidden: int = Field(ge=0)
    cls_token: bool
    tactile_channels: int = Field(3, gt=0)
    # The ablation switches of model_export.config.ViTaPEsConfig, for the record (the service reads none).
    local_pe: Literal["learned", "sinusoidal", "none"] = "learned"
    global_pe: Literal["learned", "sinusoidal", "none"] = "learned"
    stem: Literal["nonlinear", "linear", "none", "pe_after"] = "nonlinear"
    modalities: Literal["both", "visual", "tactile"] = "both"
    sinusoid_scale: float = 1.0
    # Contact-aware tactile token pruning inside the graph: the K tactile patches kept (0: all).
    tactile_keep: int = Field(0, ge=0)
    # Pruning of inattentive tokens from block `attentive_from` on: CLS and `attentive_keep` go on (0: off).
    attentive_keep: int = Field(0, ge=0)
    attentive_from: int = Field(1, ge=0)
    # EViT's fused token: the tokens that pruning drops go on averaged into one.
    attentive_fuse: bool = False
    # Token merging (ToMe): the tokens merged in each block (0: off).
    merge_tokens: int = Field(0, ge=0)


class InputEntry(Schema):
    onnx_name: str
    size: tuple[int, int]
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    # Which channels [start, stop) of the ONNX input this image fills: a two-sensor bundle feeds
    # `tactile` into channels 0-2 and `tactile_b` into 3-5 of the one 6-channel "tactile" input.
    channels: tuple[int, int] = (0, 3)


class Inputs(Schema):
    """The images a pair must carry: `visual`, `tactile`, and `tactile_b` exactly when present."""

    visual: InputEntry
    tactile: InputEntry
    tactile_b: InputEntry | None = None

    @property
    def pair_fields(self) -> tuple[str, ...]:
        return ("visual", "tactile", "tactile_b") if self.tactile_b is not None else ("visual", "tactile")


class EmbeddingOutput(Schema):
    onnx_name: str
    dim: int = Field(gt=0)


class HeadOutput(Schema):
    name: str
    onnx_name: str
    labels: list[str] = Field(min_length=1)


class Outputs(Schema):
    embedding: EmbeddingOutput
    heads: list[HeadOutput] = Field(min_length=1)


class FileEntry(Schema):
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")


class Training(Schema):
    data: str
    metrics: dict[str, float]
    steps: int | None = None
    train_seconds: float | None = None


class Provenance(Schema):
    """How the model was made (model_export/training/provenance.py): the training run's resolved
    config, the code's git commit and whether its tree had uncommitted changes, the sha256 of the
    data's split files, and the library versions. Bundles from before it have none."""

    config: dict[str, Any]
    commit: str | None
    dirty: bool | None
    data_files: dict[str, str]
    versions: dict[str, str | None]


class TactileReference(Schema):
    """Tactile frames are fed minus their sensor's no-contact frame (vitapes_bundle/preprocess.py): the
    frames the bundle holds, by sensor name, and the one training subtracted (the default)."""

    mode: Literal["subtract"] = "subtract"
    trained_on: str = Field(pattern=SENSOR_NAME_PATTERN)
    frames: dict[str, str] = Field(min_length=1)  # sensor name -> file in the bundle, listed in `files`

    @model_validator(mode="after")
    def _trained_on_is_held(self) -> TactileReference:
        if self.trained_on not in self.frames:
            raise ValueError(f"'trained_on' {self.trained_on!r} has no entry in 'frames'")
        for name in self.frames:
            if not re.fullmatch(SENSOR_NAME_PATTERN, name):
                raise ValueError(f"sensor name {name!r} must match {SENSOR_NAME_PATTERN}")
        return self


class Preprocess(Schema):
    color: Literal["RGB"]
    scale: Literal["1/255"]
    # Training decodes every pixel and resizes with INTER_AREA. "jpeg-dct-scaled" (large JPEGs decoded
    # at reduced DCT scale) and "cv2.INTER_LINEAR" (vitapes_bundle.preprocess) are allowed only with the
    # passing check of exactly that pair that `python -m model_export decode-check --apply` writes.
    resize: Literal["cv2.INTER_AREA", "cv2.INTER_LINEAR"]
    decode: Literal["full", "jpeg-dct-scaled"] = "full"
    decode_check: DecodeCheck | None = None
    tactile_reference: TactileReference | None = None

    @model_validator(mode="after")
    def _served_decoding_is_checked(self) -> Preprocess:
        if (self.decode, self.resize) == ("full", "cv2.INTER_AREA"):
            return self
        served = f"decode {self.decode!r} with resize {self.resize!r}"
        if self.decode_check is None:
            raise ValueError(
                f"{served} needs 'decode_check'; `python -m model_export decode-check --apply` measures it"
            )
        if (self.decode_check.decode, self.decode_check.resize) != (self.decode, self.resize):
            raise ValueError(
                f"{served}: 'decode_check' measured decode {self.decode_check.decode!r} with "
                f"resize {self.decode_check.resize!r}; run decode-check for what is declared"
            )
        if failures := self.decode_check.failures():
            raise ValueError(f"'decode_check' misses the accuracy gate: {'; '.join(failures)}")
        return self


class Manifest(Schema):
    format: Literal["vitapes-bundle/1"]
    name: str = Field(min_length=1, pattern=r"^[A-Za-z0-9._-]+$")
    version: str = Field(min_length=1)
    architecture: ArchitectureSpec
    inputs: Inputs
    preprocess: Preprocess
    outputs: Outputs
    files: dict[str, FileEntry]
    training: Training
    precisions: dict[str, PrecisionEntry] = {}
    provenance: Provenance | None = None

    def model_files(self) -> list[str]:
        """model.onnx and every precision's model files, sorted."""
        return sorted({"model.onnx", *(f for p in self.precisions.values() for f in p.model_files())})
