"""From data to a gated bundle in one command: `python -m model_export ship --config run.yaml
--eval-data DIR --out models/NAME`.

The steps are the verbs a user would run by hand, in order, on a bundle staged beside `--out`:
train (in `run_dir`, resuming if stopped), export (its parity check against torch), quantize (int8,
every precision measured on the precisions' gate), the declared decoding's check, evaluate, and
the model card written from those results. Only a bundle whose export parity and decoding checks
pass is moved to `--out`; a precision that fails its gate everywhere is left out of it (the
service then serves the others, as for any bundle without that precision) and named in the summary.
"""

from __future__ import annotations

import json
import logging
import shutil
import sys
from pathlib import Path
from typing import Any, Literal

from pydantic import Field

from model_export.training.options import TrainConfig

logger = logging.getLogger(__name__)


class ShipConfig(TrainConfig):
    """The training run's keys (as `train` takes them) and what to make of its model."""

    out: Path = Field(description="the bundle folder to write, e.g. models/NAME (written only if every check passes)")
    run_dir: Path | None = Field(None, description="the training run's folder (checkpoints, resume); default runs/NAME")
    eval_data: Path = Field(description="the evaluation set (its test split): gates, accuracy, the card's figures")
    cross_data: Path | None = Field(None, description="the same contacts through another sensor (transfer)")
    references_data: Path | None = Field(None, description="labelled folder for references.npz (default eval_data)")
    references_split: str = "train"
    per_class: int = Field(4, ge=1, description="references per category")
    name: str = Field("", description="the bundle's name (default: the folder's)")
    version: str = "1.0.0"
    quantize: Literal["nncf", "ort-static", "ort-dynamic", "none"] = Field(
        "nncf", description="how the int8 file is made (quantize's method); none: fp32 only"
    )
    calib_pairs: int = Field(300, ge=1, description="training pairs that calibrate int8")
    gate_pairs: int = Field(500, ge=1, description="evaluation pairs each precision and decoding is gated on")
    decode: Literal["full", "jpeg-dct-scaled"] = Field(
        "full",
        description="the decoding to serve: full (the training's, nothing to check) or jpeg-dct-scaled (checked: "
        "no bundle if it fails its gate)",
    )

    def run_folder(self) -> Path:
        return self.run_dir or Path("runs") / self.out.name

    def train_config(self) -> TrainConfig:
        """The run as `train` takes it: every training key, `out` the run folder."""
        keys = set(TrainConfig.model_fields) - {"out"}
        return TrainConfig.model_validate({**self.model_dump(include=keys), "out": self.run_folder()})


class CheckFailed(RuntimeError):
    """A check that leaves no bundle: which one, and by how much."""


def ship(cfg: ShipConfig) -> dict[str, Any]:
    """Every step, then the staged bundle moved to `cfg.out`; the summary."""
    from model_export.cli.typed import write_config
    from model_export.training.loop import train

    run = cfg.train_config()
    write_config(cfg, run.out / "ship.yaml")
    final = train(run.architecture(), run)
    staging = cfg.out.parent / f".{cfg.out.name}.staging"
    shutil.rmtree(staging, ignore_errors=True)
    try:
        summary = make_bundle(cfg, final, staging)
        replace_folder(staging, cfg.out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    logger.info("shipped %s", cfg.out)
    return {"bundle": str(cfg.out), **summary}


def make_bundle(cfg: ShipConfig, final: Path, staging: Path) -> dict[str, Any]:
    from model_export.card import render_card
    from model_export.evaluate import evaluate, write_report

    export_report, meta = export_checked(cfg, final, staging)
    precisions = quantize_gated(cfg, staging)
    decoding = decode_checked(cfg, staging)
    report = evaluate(staging, cfg.eval_data, cfg.cross_data, progress=cfg.progress)
    write_report(report, cfg.run_folder() / "eval.json")
    record_metrics(staging, report["manifest_metrics"])
    command = " ".join(["python -m model_export", *sys.argv[1:]]) if sys.argv[1:2] == ["ship"] else None
    card = render_card(cfg, meta, export_report, precisions, decoding, report, command)
    (staging / "MODEL_CARD.md").write_text(card)
    return {
        "export": export_report,
        "precisions": precisions,
        "decoding": decoding,
        "metrics": report["manifest_metrics"],
    }


def export_checked(cfg: ShipConfig, final: Path, staging: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """Export with its parity check; a failure is a CheckFailed that names the differences."""
    from model_export.export import ParityError, copy_sensor_frames, export_bundle
    from model_export.training.checkpoints import load_checkpoint

    model, meta = load_checkpoint(final)
    frames = copy_sensor_frames(meta, final.parent, {}, staging)
    try:
        _, report = export_bundle(
            model,
            meta,
            staging,
            name=cfg.name or cfg.out.name,
            version=cfg.version,
            references_data=cfg.references_data or cfg.eval_data,
            references_split=cfg.references_split,
            per_class=cfg.per_class,
            sensor_frames=frames,
        )
    except ParityError as exc:
        raise CheckFailed(f"export parity check failed: {exc}") from None
    return report, meta


def quantize_gated(cfg: ShipConfig, staging: Path) -> dict[str, Any]:
    """int8 made and every precision measured; a precision whose every check fails is left out."""
    if cfg.quantize == "none":
        return {"kept": [], "left_out": {}, "checks": {}}
    from model_export.quantize import quantize_bundle

    report = quantize_bundle(
        staging,
        cfg.data,
        cfg.eval_data,
        method=cfg.quantize,
        calib_pairs=cfg.calib_pairs,
        eval_pairs=cfg.gate_pairs,
    )
    left_out = drop_failing_precisions(staging)
    manifest = json.loads((staging / "manifest.json").read_text())
    checks = report.get("checks", {})
    return {"kept": sorted(manifest.get("precisions", {})), "left_out": left_out, "checks": checks}


def drop_failing_precisions(bundle: Path) -> dict[str, list[str]]:
    """Remove from the manifest (and the folder) each precision whose checks all fail the gate;
    returns what each failed on, by precision."""
    from vitapes_bundle.bundle import PrecisionEntry, load_bundle, write_manifest

    manifest = json.loads((bundle / "manifest.json").read_text())
    left_out: dict[str, list[str]] = {}
    for precision, raw in list(manifest.get("precisions", {}).items()):
        entry = PrecisionEntry.model_validate(raw)
        failures = [f"{c.runtime}: {f}" for c in entry.checks for f in c.failures()]
        if entry.checks and all(c.failures() for c in entry.checks):
            left_out[precision] = failures
            del manifest["precisions"][precision]
            for name in entry.model_files():
                if name != "model.onnx":
                    (bundle / name).unlink(missing_ok=True)
    if left_out:
        logger.warning("left out of the bundle, failing the gate: %s", left_out)
        write_manifest(bundle, manifest)
        load_bundle(bundle)
    return left_out


def decode_checked(cfg: ShipConfig, staging: Path) -> dict[str, Any]:
    """The declared decoding's check (none for the training's own); a failure is a CheckFailed."""
    if cfg.decode == "full":
        return {"decode": "full", "checked": False}
    from model_export.decode_check import decode_check

    report = decode_check(staging, cfg.eval_data, cfg.gate_pairs, apply=True, decode=cfg.decode, others=False)
    if report["failures"]:
        raise CheckFailed(f"decode check of {cfg.decode} failed: {'; '.join(report['failures'])}")
    return {"decode": cfg.decode, "checked": True, "check": report["check"]}


def record_metrics(bundle: Path, metrics: dict[str, float]) -> None:
    from vitapes_bundle.bundle import load_bundle, write_manifest

    manifest = json.loads((bundle / "manifest.json").read_text())
    manifest["training"]["metrics"] = metrics
    write_manifest(bundle, manifest)
    load_bundle(bundle)


def replace_folder(new: Path, target: Path) -> None:
    """`new` becomes `target`; a bundle already there is replaced only once the new one is whole."""
    old = target.parent / f".{target.name}.old"
    shutil.rmtree(old, ignore_errors=True)
    if target.exists():
        target.rename(old)
    new.rename(target)
    shutil.rmtree(old, ignore_errors=True)
