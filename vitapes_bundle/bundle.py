"""The model bundle (format "vitapes-bundle/1"): load, verify, and describe it.

A bundle folder holds manifest.json, model.onnx, references.npz and MODEL_CARD.md, and, for a model
fed difference frames, sensors/<name>.png: each sensor's no-contact frame (vitapes_bundle/sensors.py).
Loading checks the manifest's schema, the sha256 sum of every listed file, the ONNX graph's input
and output names and shapes against the manifest, the reference gallery's arrays and the sensor
frames. Any mismatch raises BundleError with a message naming the file and the field. The exporter
and the service both call this.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import onnx
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from vitapes_bundle.errors import BundleError, UnknownSensor
from vitapes_bundle.preprocess import InputSpec
from vitapes_bundle.sensors import SENSOR_NAME_PATTERN, frames_in, load_frame
from vitapes_bundle.signature import Signature, Tensor

logger = logging.getLogger(__name__)

FORMAT = "vitapes-bundle/1"
MANIFEST = "manifest.json"
REQUIRED_FILES = ("model.onnx", "references.npz")  # besides the precisions' model files


class _Schema(BaseModel):
    """Every key the exporter writes is modelled; an unknown key is an error, so the writer
    (model_export.export, which builds the manifest from these models) and the reader cannot drift."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class ArchitectureSpec(_Schema):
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


class InputEntry(_Schema):
    onnx_name: str
    size: tuple[int, int]
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    # Which channels [start, stop) of the ONNX input this image fills: a two-sensor bundle feeds
    # `tactile` into channels 0-2 and `tactile_b` into 3-5 of the one 6-channel "tactile" input.
    channels: tuple[int, int] = (0, 3)


class Inputs(_Schema):
    """The images a pair must carry: `visual`, `tactile`, and `tactile_b` exactly when present."""

    visual: InputEntry
    tactile: InputEntry
    tactile_b: InputEntry | None = None

    @property
    def pair_fields(self) -> tuple[str, ...]:
        return ("visual", "tactile", "tactile_b") if self.tactile_b is not None else ("visual", "tactile")


class EmbeddingOutput(_Schema):
    onnx_name: str
    dim: int = Field(gt=0)


class HeadOutput(_Schema):
    name: str
    onnx_name: str
    labels: list[str] = Field(min_length=1)


class Outputs(_Schema):
    embedding: EmbeddingOutput
    heads: list[HeadOutput] = Field(min_length=1)


class FileEntry(_Schema):
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")


class Training(_Schema):
    data: str
    metrics: dict[str, float]
    steps: int | None = None
    train_seconds: float | None = None


class Gate(_Schema):
    """The accuracy gate a precision must meet, against ONNX Runtime fp32 on the evaluation pairs,
    before `auto` may serve it. The primary head is the manifest's first (category by default)."""

    min_top1_agreement: float = 0.99
    min_cosine: float = 0.99
    max_accuracy_drop: float = 0.005


GATE = Gate()
FLOAT_SLACK = 1e-9  # what float arithmetic adds to a difference of two ratios of pair counts


class PrecisionCheck(_Schema):
    """One runtime at one precision, measured against ONNX Runtime fp32 on `pairs` evaluation pairs."""

    runtime: Literal["onnxruntime", "openvino"]
    pairs: int = Field(gt=0)
    data: str
    top1_agreement: dict[str, float]  # per head: share of pairs with the same top-1 label as fp32
    min_cosine: float  # smallest cosine between this engine's embedding and fp32's
    accuracy: dict[str, float]  # per head, top-1 against the labels
    fp32_accuracy: dict[str, float]
    # The model file this runtime ran and serves, where it is not the precision's own `file`: ONNX
    # Runtime serves int8 from a dynamically quantised file (its AVX2 kernels run that form faster
    # than the QDQ file OpenVINO reads). Listed in `files` like every model file.
    file: str | None = None
    method: str | None = None  # how `file` was made
    cpu: str | None = None  # the CPU the check ran on (as lscpu names it); None: not recorded

    def failures(self, gate: Gate = GATE) -> list[str]:
        """What misses the gate (empty: passed), judged on the primary (first) head."""
        return gate_failures(self.top1_agreement, self.min_cosine, self.accuracy, self.fp32_accuracy, "fp32", gate)


class DecodeCheck(_Schema):
    """The served decoding (`decode`, `resize`: JPEG frames at reduced DCT scale, a bilinear resize)
    against the training's (every pixel, INTER_AREA), both through ONNX Runtime fp32 on `pairs`
    evaluation pairs: the precisions' gate, with the training's decoding the reference."""

    pairs: int = Field(gt=0)
    data: str
    # what was measured; the defaults are what checks written before `resize` existed measured
    decode: Literal["full", "jpeg-dct-scaled"] = "jpeg-dct-scaled"
    resize: Literal["cv2.INTER_AREA", "cv2.INTER_LINEAR"] = "cv2.INTER_AREA"
    top1_agreement: dict[str, float]  # per head: share of pairs with the same top-1 label
    min_cosine: float  # smallest cosine between the two decodings' embeddings
    accuracy: dict[str, float]  # per head, top-1 against the labels, the served decoding
    full_decode_accuracy: dict[str, float]  # the same with the training's decoding

    def failures(self, gate: Gate = GATE) -> list[str]:
        return gate_failures(
            self.top1_agreement, self.min_cosine, self.accuracy, self.full_decode_accuracy, "full decoding", gate
        )


def gate_failures(
    top1_agreement: dict[str, float],
    min_cosine: float,
    accuracy: dict[str, float],
    reference_accuracy: dict[str, float],
    reference: str,
    gate: Gate = GATE,
) -> list[str]:
    """What misses `gate` (empty: passed) against `reference`, judged on the primary (first) head."""
    head = next(iter(top1_agreement))
    out = []
    if top1_agreement[head] < gate.min_top1_agreement:
        out.append(f"{head} top-1 agreement {top1_agreement[head]:.4f} < {gate.min_top1_agreement}")
    if min_cosine < gate.min_cosine:
        out.append(f"min embedding cosine {min_cosine:.4f} < {gate.min_cosine}")
    drop = reference_accuracy[head] - accuracy[head]
    # A drop of exactly the limit passes: one pair in 200 is 0.5 points, and 0.900 - 0.895 is
    # 0.0050000000000000044 in floating point.
    if drop > gate.max_accuracy_drop + FLOAT_SLACK:
        out.append(f"{head} accuracy {drop * 100:.2f} points below {reference} (> {gate.max_accuracy_drop * 100})")
    return out


class TactileReference(_Schema):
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


class Preprocess(_Schema):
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


class PrecisionEntry(_Schema):
    """A precision the bundle offers: its model file (listed in `files`) and how it was checked."""

    file: str
    method: str
    checks: list[PrecisionCheck] = []

    def model_files(self) -> list[str]:
        """The precision's file and every runtime's own file, once each."""
        return list(dict.fromkeys([self.file, *(c.file for c in self.checks if c.file)]))


class Manifest(_Schema):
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

    def model_files(self) -> list[str]:
        """model.onnx and every precision's model files, sorted."""
        return sorted({"model.onnx", *(f for p in self.precisions.values() for f in p.model_files())})


@dataclass(frozen=True)
class References:
    embeddings: np.ndarray  # (R, D) float32, rows L2-normalised
    ids: np.ndarray  # (R,) str
    labels: np.ndarray  # (R,) str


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
        return info


def _spec(entry: InputEntry, preprocess: Preprocess) -> InputSpec:
    return InputSpec(entry.size, entry.mean, entry.std, preprocess.decode, preprocess.resize)


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def write_manifest(folder: Path, manifest: dict[str, Any]) -> None:
    """Fill in the sha256 sums of the bundle's files (REQUIRED_FILES and the precisions' model
    files), check the whole against the schema above, and write manifest.json. The exporter, the
    references and the quantize commands all write through this."""
    frames = ((manifest.get("preprocess") or {}).get("tactile_reference") or {}).get("frames", {})
    models = [
        f for p in manifest.get("precisions", {}).values() for f in PrecisionEntry.model_validate(p).model_files()
    ]
    names = [*REQUIRED_FILES, *models, *frames.values()]
    files = {n: {"sha256": sha256_of(folder / n)} for n in dict.fromkeys(names)}
    checked = Manifest.model_validate({**manifest, "files": files}).model_dump(mode="json")
    (folder / MANIFEST).write_text(json.dumps(checked, indent=2) + "\n")


def read_manifest(folder: Path) -> Manifest:
    path = folder / MANIFEST
    if not path.is_file():
        raise BundleError(f"{path}: not found (is {folder} a model bundle?)")
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise BundleError(f"{path}: not valid JSON ({exc})") from exc
    try:
        return Manifest.model_validate(raw)
    except ValidationError as exc:
        first = exc.errors()[0]
        field = ".".join(str(p) for p in first["loc"]) or "(root)"
        raise BundleError(f"{path}: field '{field}': {first['msg']}") from exc


def verify_files(folder: Path, manifest: Manifest) -> None:
    for required in REQUIRED_FILES:
        if required not in manifest.files:
            raise BundleError(f"{folder / MANIFEST}: field 'files.{required}' is missing")
    for name, entry in manifest.files.items():
        path = folder / name
        if not path.is_file():
            raise BundleError(f"{path}: listed in manifest.json 'files' but not found")
        actual = sha256_of(path)
        if actual != entry.sha256:
            raise BundleError(
                f"{path}: sha256 {actual} does not match manifest.json 'files.{name}.sha256' {entry.sha256}"
            )
    for precision, p in manifest.precisions.items():
        for file in p.model_files():
            if file not in manifest.files:
                raise BundleError(
                    f"{folder / MANIFEST}: model file {file!r} of 'precisions.{precision}' is not listed "
                    "in 'files' (every model file needs its sha256)"
                )
    reference = manifest.preprocess.tactile_reference
    for sensor, file in reference.frames.items() if reference else ():
        if file not in manifest.files:
            raise BundleError(
                f"{folder / MANIFEST}: 'preprocess.tactile_reference.frames.{sensor}' {file!r} "
                "is not listed in 'files' (every frame needs its sha256)"
            )


def verify_inputs(folder: Path, manifest: Manifest) -> None:
    """The tactile images must fill the declared tactile channels: 3 -> `tactile`; 6 -> `tactile`
    in channels [0, 3) and `tactile_b` in [3, 6) of the same ONNX input."""
    channels = manifest.architecture.tactile_channels
    t, b = manifest.inputs.tactile, manifest.inputs.tactile_b
    where = folder / MANIFEST
    if channels not in (3, 6):
        raise BundleError(f"{where}: 'architecture.tactile_channels' is {channels}; want 3 (one sensor) or 6 (two)")
    if channels == 6 and b is None:
        raise BundleError(
            f"{where}: 'architecture.tactile_channels' is 6 but 'inputs.tactile_b' is missing "
            "(two sensors need both tactile inputs)"
        )
    if channels == 3 and b is not None:
        raise BundleError(f"{where}: 'inputs.tactile_b' is given but 'architecture.tactile_channels' is 3")
    if tuple(t.channels) != (0, 3) or (b is not None and (tuple(b.channels) != (3, 6) or b.onnx_name != t.onnx_name)):
        raise BundleError(
            f"{where}: 'inputs.tactile.channels' must be [0, 3] and 'inputs.tactile_b' must fill "
            "channels [3, 6] of the same ONNX input"
        )
    if tuple(manifest.inputs.visual.channels) != (0, 3):
        raise BundleError(f"{where}: 'inputs.visual.channels' must be [0, 3]")


def _dims(value_info: onnx.ValueInfoProto) -> list[int | str]:
    shape = value_info.type.tensor_type.shape
    return [d.dim_value if d.HasField("dim_value") else (d.dim_param or "?") for d in shape.dim]


def verify_onnx(path: Path, manifest: Manifest) -> None:
    """Input/output names and shapes of the graph against the manifest (no session is built)."""
    model = onnx.load(str(path), load_external_data=False)
    inputs = {i.name: _dims(i) for i in model.graph.input}
    outputs = {o.name: _dims(o) for o in model.graph.output}
    for modality in ("visual", "tactile"):
        entry: InputEntry = getattr(manifest.inputs, modality)
        if entry.onnx_name not in inputs:
            raise BundleError(
                f"{path}: has no input '{entry.onnx_name}' "
                f"(manifest.json 'inputs.{modality}.onnx_name'); inputs are {sorted(inputs)}"
            )
        dims = inputs[entry.onnx_name]
        want_c = manifest.architecture.tactile_channels if modality == "tactile" else 3
        if len(dims) == 4 and isinstance(dims[1], int) and dims[1] != want_c:
            raise BundleError(
                f"{path}: input '{entry.onnx_name}' has {dims[1]} channels; manifest.json "
                f"declares {want_c} ('architecture.tactile_channels' for tactile)"
            )
        if len(dims) != 4 or dims[2:] != list(entry.size) or isinstance(dims[0], int):
            raise BundleError(
                f"{path}: input '{entry.onnx_name}' has shape {dims}; manifest.json "
                f"'inputs.{modality}.size' wants [batch, C, {entry.size[0]}, {entry.size[1]}]"
                " with a dynamic batch"
            )
    wanted = [(manifest.outputs.embedding.onnx_name, manifest.outputs.embedding.dim, "outputs.embedding")]
    wanted += [(h.onnx_name, len(h.labels), f"outputs.heads[{h.name}]") for h in manifest.outputs.heads]
    for name, width, field in wanted:
        if name not in outputs:
            raise BundleError(f"{path}: has no output '{name}' (manifest.json '{field}.onnx_name')")
        if len(outputs[name]) != 2 or outputs[name][1] != width:
            raise BundleError(
                f"{path}: output '{name}' has shape {outputs[name]}; manifest.json '{field}' implies [batch, {width}]"
            )


def load_references(path: Path, dim: int) -> References:
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in ("embeddings", "ids", "labels") if k in data}
    except ValueError as exc:
        raise BundleError(f"{path}: must load with numpy allow_pickle=False ({exc})") from exc
    for key in ("embeddings", "ids", "labels"):
        if key not in arrays:
            raise BundleError(f"{path}: array '{key}' is missing")
    emb = arrays["embeddings"]
    if emb.dtype != np.float32 or emb.ndim != 2 or emb.shape[1] != dim:
        raise BundleError(f"{path}: 'embeddings' is {emb.dtype} {emb.shape}; want float32 [R, {dim}]")
    if len(arrays["ids"]) != len(emb) or len(arrays["labels"]) != len(emb):
        raise BundleError(f"{path}: 'ids' and 'labels' must have one entry per embedding row")
    if len(emb) and not np.allclose(np.linalg.norm(emb, axis=1), 1.0, atol=1e-3):
        raise BundleError(f"{path}: 'embeddings' rows must be L2-normalised")
    return References(emb, arrays["ids"].astype(str), arrays["labels"].astype(str))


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
