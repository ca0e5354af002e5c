"""The bundle verbs: `export`, `quantize`, `check-precisions`, `decode-check`, `references`,
`evaluate` and `from-onnx`, each a typed config and the function that runs it."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from model_export.cli.typed import Verb

QuantizeMethod = Literal["nncf", "ort-static", "ort-dynamic"]
METHOD_HELP = (
    "nncf/ort-static: model.int8.onnx from calibration pairs, every precision re-measured; "
    "ort-dynamic: ONNX Runtime's own int8 file added beside it (no calibration), its check re-measured"
)
EVAL_DATA_HELP = "folder whose test split measures the accuracy gate (default: the calibration folder)"


class _Config(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)


class ExportConfig(_Config):
    """Export a checkpoint to a verified ONNX model bundle."""

    checkpoint: Path = Field(description="final.safetensors (its .json sidecar beside it)")
    out: Path = Field(description="bundle folder, e.g. models/NAME")
    name: str = Field("", description="bundle name (default: the folder name)")
    version: str = "1.0.0"
    references_data: Path | None = Field(None, description="labelled Touch-and-Go style folder for references.npz")
    references_split: str = "test"
    per_class: int = Field(4, ge=1, description="references per category")
    metrics: Path | None = Field(None, description="evaluate --json output; its manifest_metrics go into the manifest")
    card: Path | None = Field(None, description="MODEL_CARD.md to include")
    sensor_frame: list[str] = Field(
        default_factory=list,
        description="NAME=IMAGE: a model trained on difference frames (train --tactile-reference): another "
        "sensor's no-contact frame for the bundle's sensors/ (repeatable)",
    )
    half_weights: bool = Field(
        False,
        description="round the weights to float16 and store them so: half the model.onnx, computed in float32; "
        "the rounding changes the model slightly, so evaluate the bundle this writes",
    )
    calib_data: Path | None = Field(None, description="Touch-and-Go style folder: its train split calibrates int8")
    eval_data: Path | None = Field(None, description=EVAL_DATA_HELP)
    method: QuantizeMethod = Field("nncf", description=METHOD_HELP)


def export(cfg: ExportConfig) -> int:
    from model_export.export import export_from_checkpoint

    print(json.dumps(export_from_checkpoint(cfg), indent=2))
    return 0


class QuantizeConfig(_Config):
    """Add a calibrated int8 model to a bundle and measure every precision."""

    bundle: Path
    data: Path = Field(description="Touch-and-Go style folder: its train split calibrates the int8 model")
    eval_data: Path | None = Field(None, description=EVAL_DATA_HELP)
    method: QuantizeMethod = Field("nncf", description=METHOD_HELP)


def quantize(cfg: QuantizeConfig) -> int:
    from model_export.quantize import quantize_bundle

    report = quantize_bundle(cfg.bundle, cfg.data, cfg.eval_data, method=cfg.method)
    print(json.dumps(report, indent=2))
    return 0


class CheckPrecisionsConfig(_Config):
    """Measure the bundle's precisions against ONNX Runtime fp32 on a data set (writes nothing unless write)."""

    bundle: Path
    data: Path = Field(description="Touch-and-Go style folder; its test split is measured")
    pairs: int = Field(500, ge=1, description="test pairs, spread over the categories")
    threads: int = Field(0, ge=0, description="engine threads (0: the runtime's default)")
    write: bool = Field(
        False,
        description="record these checks in manifest.json `precisions` (each replaces that runtime's check of its "
        "precision; a combination that passes becomes verified)",
    )
    int8_file: Path | None = Field(
        None, description="a candidate int8 file to measure as ONNX Runtime's int8 instead of the bundle's files"
    )

    @model_validator(mode="after")
    def _measure_or_write(self) -> CheckPrecisionsConfig:
        if self.int8_file and self.write:
            raise ValueError("--int8-file measures a file the bundle does not hold: it cannot be written with --write")
        return self


def check_precisions(cfg: CheckPrecisionsConfig) -> int:
    from model_export.quantize import precisions_report

    report = precisions_report(cfg.bundle, cfg.data, cfg.pairs, cfg.threads, cfg.int8_file, cfg.write)
    print(json.dumps(report, indent=2))
    return 1 if any(r["failures"] for r in report.values()) else 0


class DecodeCheckConfig(_Config):
    """Measure a faster decoding (large JPEGs at reduced DCT scale, a bilinear resize) against the
    training's; apply declares it in the manifest if it passes the accuracy gate."""

    bundle: Path
    data: Path = Field(description="Touch-and-Go style folder; its test split is measured")
    pairs: int = Field(500, ge=1, description="test pairs, spread over the categories")
    decode: str = Field("jpeg-dct-scaled", description="the decoding to serve (vitapes_bundle.preprocess.DECODES)")
    resize: str = Field("cv2.INTER_AREA", description="the resize to serve (vitapes_bundle.preprocess.RESIZES)")
    apply: bool = Field(False, description="write preprocess.decode, preprocess.resize and the check if it passes")
    fp32_only: bool = Field(False, description="the gate alone: skip reporting the other engines on the new decoding")

    @model_validator(mode="after")
    def _known(self) -> DecodeCheckConfig:
        from vitapes_bundle.preprocess import DECODES, RESIZES

        if self.decode not in DECODES:
            raise ValueError(f"--decode {self.decode!r}: choose one of {', '.join(DECODES)}")
        if self.resize not in RESIZES:
            raise ValueError(f"--resize {self.resize!r}: choose one of {', '.join(sorted(RESIZES))}")
        return self


def decode_check(cfg: DecodeCheckConfig) -> int:
    from model_export.decode_check import decode_check as check

    report = check(
        cfg.bundle, cfg.data, cfg.pairs, apply=cfg.apply, decode=cfg.decode, resize=cfg.resize, others=not cfg.fp32_only
    )
    print(json.dumps(report, indent=2))
    return 1 if report["failures"] else 0


class ReferencesConfig(_Config):
    """Rebuild a bundle's references.npz from a labelled folder."""

    bundle: Path
    data: Path
    split: str = "test"
    per_class: int = Field(4, ge=1)


def references(cfg: ReferencesConfig) -> int:
    from model_export.references import rebuild_references

    print(json.dumps({"bundle": str(cfg.bundle), "references": rebuild_references(cfg)}))
    return 0


class EvaluateConfig(_Config):
    """Top-1 per head, zero-shot, cross-sensor and tactile masking of a bundle."""

    bundle: Path
    data: Path = Field(description="folder with test.txt (queries) and train.txt (references)")
    cross_data: Path | None = Field(None, description="the same contacts rendered by another sensor")
    json_out: Path | None = Field(None, alias="json", description="write the report here")
    mask_fractions: tuple[float, ...] = Field(
        (0.0, 0.2, 0.4, 0.6, 0.8, 1.0), description="fractions of tactile patches blanked for the masking curve"
    )
    progress: bool = Field(True, description="a progress bar over each pass's batches")


def evaluate(cfg: EvaluateConfig) -> int:
    from model_export.evaluate import evaluate as run
    from model_export.evaluate import write_report

    report = run(cfg.bundle, cfg.data, cfg.cross_data, mask_fractions=cfg.mask_fractions, progress=cfg.progress)
    if cfg.json_out:
        write_report(report, cfg.json_out)
    print(json.dumps(report, indent=2))
    return 0


class FromOnnxConfig(_Config):
    """Rebuild a torch checkpoint from a bundle's model.onnx (to fine-tune), token pruning on or off."""

    bundle: Path
    out: Path = Field(description="checkpoint path without suffix: writes .safetensors + .json")
    tactile_keep: int | None = Field(None, description="as train's: the same weights with tactile token pruning")
    attentive_keep: int | None = Field(None, description="as train's")
    attentive_from: int | None = Field(None, description="as train's")
    attentive_fuse: bool = Field(
        False, description="as train's (on only: a fused model stays fused unless pruned again)"
    )
    merge_tokens: int | None = Field(None, description="as train's")

    def pruning(self) -> dict[str, Any]:
        fields = ("tactile_keep", "attentive_keep", "attentive_from", "merge_tokens")
        given = {k: v for k in fields if (v := getattr(self, k)) is not None}
        return {**given, "attentive_fuse": True} if self.attentive_fuse else given


def from_onnx(cfg: FromOnnxConfig) -> int:
    from model_export.from_onnx import checkpoint_from_bundle

    print(json.dumps(checkpoint_from_bundle(cfg.bundle, cfg.out.with_suffix(""), cfg.pruning())))
    return 0


VERBS = (
    Verb("export", "export a checkpoint to a verified ONNX model bundle", ExportConfig, export),
    Verb("quantize", "add a calibrated int8 model to a bundle and measure every precision", QuantizeConfig, quantize),
    Verb(
        "check-precisions",
        "measure a bundle's precisions against ONNX Runtime fp32 (writes nothing unless --write)",
        CheckPrecisionsConfig,
        check_precisions,
    ),
    Verb(
        "decode-check",
        "measure a faster decoding against the training's (--apply declares it)",
        DecodeCheckConfig,
        decode_check,
    ),
    Verb("references", "rebuild a bundle's references.npz from a labelled folder", ReferencesConfig, references),
    Verb(
        "evaluate", "top-1 per head, zero-shot, cross-sensor and tactile masking of a bundle", EvaluateConfig, evaluate
    ),
    Verb(
        "from-onnx", "rebuild a torch checkpoint from a bundle's model.onnx (to fine-tune)", FromOnnxConfig, from_onnx
    ),
)
