"""Export a trained ViTaPEs checkpoint to a verified ONNX model bundle (DESIGN §4).

Steps: torch -> model.onnx (opset 17, dynamic batch, one self-contained file) -> onnx.checker (full
check) -> parity against torch at batch 1, 3 and 8 (max abs difference <= 1e-4) -> references.npz
from a labelled set, embedded with the exported ONNX model itself -> manifest.json with sha256 sums
-> MODEL_CARD.md -> vitapes_bundle.bundle.load_bundle() as the final gate.
"""

from __future__ import annotations

import copy
import json
import logging
import shutil
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import onnx
import onnxruntime as ort
import torch

from model_export.model import ViTaPEs
from vitapes_bundle.bundle import FORMAT, Bundle, Manifest, load_bundle, write_manifest

if TYPE_CHECKING:
    from model_export.cli.bundle_verbs import ExportConfig

logger = logging.getLogger(__name__)

OPSET = 17
PARITY_TOLERANCE = 1e-4
PARITY_BATCHES = (1, 3, 8)


class _OnnxWrapper(torch.nn.Module):
    """Positional outputs in a fixed order: embedding, then one logits tensor per head."""

    def __init__(self, model: ViTaPEs) -> None:
        super().__init__()
        self.model = model

    def forward(self, visual: torch.Tensor, tactile: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.model(visual, tactile)
        emb = out["embedding"]
        unused = {"visual": tactile, "tactile": visual}.get(self.model.cfg.modalities)
        if unused is not None:
            # A single-modality ablation ignores one input; the exporter would drop it from the graph.
            # Touch it with a zero-weighted term so every bundle keeps the same two inputs.
            emb = emb + 0.0 * unused.flatten(1)[:, :1]
        return (emb, *(out[name] for name in self.model.heads))


def output_names(model: ViTaPEs) -> list[str]:
    return ["embedding", *(f"{name}_logits" for name in model.heads)]


def export_onnx(model: ViTaPEs, path: Path) -> float:
    """Write a self-contained model.onnx with a dynamic batch axis; returns seconds taken."""
    cfg = model.cfg
    start = time.perf_counter()
    model = model.eval()
    s = cfg.img_size
    example = (torch.randn(2, cfg.visual_channels, s, s), torch.randn(2, cfg.tactile_channels, s, s))
    names = output_names(model)
    dynamic = {n: {0: "batch"} for n in ["visual", "tactile", *names]}
    path.parent.mkdir(parents=True, exist_ok=True)
    with torch.no_grad():
        torch.onnx.export(
            _OnnxWrapper(model),
            example,
            str(path),
            input_names=["visual", "tactile"],
            output_names=names,
            dynamic_axes=dynamic,
            opset_version=OPSET,
            dynamo=False,
        )
    proto = onnx.load(str(path))
    _fix_output_widths(proto, model)
    onnx.save(proto, str(path))
    onnx.checker.check_model(proto, full_check=True)
    if any(t.data_location == onnx.TensorProto.EXTERNAL for t in proto.graph.initializer):
        raise RuntimeError(f"{path}: export wrote external data; the bundle needs one self-contained file")
    return time.perf_counter() - start


def _fix_output_widths(proto: onnx.ModelProto, model: ViTaPEs) -> None:
    """Write each output's width into the graph. The TorchScript exporter leaves it symbolic where
    no layer fixes it (with stem "none" the embedding comes straight from a Gather), and the
    service refuses a bundle whose output shapes disagree with its manifest."""
    widths = {
        "embedding": model.cfg.embed_dim,
        **{f"{name}_logits": layer.out_features for name, layer in model.heads.items()},
    }
    for output in proto.graph.output:
        dim = output.type.tensor_type.shape.dim[1]
        if dim.HasField("dim_param"):
            dim.ClearField("dim_param")
        dim.dim_value = widths[output.name]


def parity(
    model: ViTaPEs, onnx_path: Path, batches: tuple[int, ...] = PARITY_BATCHES, seed: int = 0
) -> dict[str, float]:
    """Max abs difference between torch and ONNX Runtime per output, over the given batch sizes.

    torch runs in float64, the exact answer: a model that chooses tokens (token merging's matching
    of near-equal similarities) can flip a near tie in torch's own float32 batched kernels, which
    would say nothing about the export.
    """
    cfg = model.cfg
    exact = _OnnxWrapper(copy.deepcopy(model).double().eval())
    session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    gen = torch.Generator().manual_seed(seed)
    worst: dict[str, float] = {}
    for b in batches:
        v = torch.randn(b, cfg.visual_channels, cfg.img_size, cfg.img_size, generator=gen)
        t = torch.randn(b, cfg.tactile_channels, cfg.img_size, cfg.img_size, generator=gen)
        with torch.no_grad():
            ref = [r.float() for r in exact(v.double(), t.double())]
        got = session.run(None, {"visual": v.numpy(), "tactile": t.numpy()})
        for name, r, g in zip(output_names(model), ref, got, strict=True):
            worst[name] = max(worst.get(name, 0.0), float(np.abs(r.numpy() - g).max()))
    return worst


class ParityError(RuntimeError):
    """The exported model does not compute what the torch model computes (within PARITY_TOLERANCE)."""


def check_parity(diffs: dict[str, float]) -> None:
    bad = {k: v for k, v in diffs.items() if v > PARITY_TOLERANCE}
    if bad:
        raise ParityError(f"ONNX Runtime differs from torch by more than {PARITY_TOLERANCE}: {bad}")


def manifest_for(
    model: ViTaPEs,
    meta: dict[str, Any],
    name: str,
    version: str,
    metrics: dict[str, float],
    sensor_frames: dict[str, str] | None = None,
) -> dict[str, Any]:
    """The manifest without its file sums, validated by the service's own schema (vitapes_bundle.bundle).
    sensor_frames: sensor name -> its no-contact frame's file in the bundle, for a model trained on
    difference frames (the checkpoint's `inputs.tactile.reference_sensor` names the training one)."""
    cfg = model.cfg
    labels = meta["labels"]
    inputs = {
        m: {
            "onnx_name": m,
            "size": list(meta["inputs"][m]["size"]),
            "mean": list(meta["inputs"][m]["mean"]),
            "std": list(meta["inputs"][m]["std"]),
        }
        for m in ("visual", "tactile")
    }
    if cfg.tactile_channels == 6:  # two sensors: the second frame fills channels 3-5 of the same input
        inputs["tactile"]["channels"] = [0, 3]
        inputs["tactile_b"] = {**inputs["tactile"], "channels": [3, 6]}
    manifest = Manifest.model_validate(
        {
            "format": FORMAT,
            "name": name,
            "version": version,
            "architecture": {
                "preset": cfg.preset,
                "img_size": cfg.img_size,
                "patch_size": cfg.patch_size,
                "embed_dim": cfg.embed_dim,
                "depth": cfg.depth,
                "num_heads": cfg.num_heads,
                "stem_hidden": cfg.stem_hidden,
                "cls_token": True,
                "local_pe": cfg.local_pe,
                "global_pe": cfg.global_pe,
                "stem": cfg.stem,
                "modalities": cfg.modalities,
                "tactile_channels": cfg.tactile_channels,
                "sinusoid_scale": cfg.sinusoid_scale,
                "tactile_keep": cfg.tactile_keep,
                "attentive_keep": cfg.attentive_keep,
                "attentive_from": cfg.attentive_from,
                "attentive_fuse": cfg.attentive_fuse,
                "merge_tokens": cfg.merge_tokens,
            },
            "inputs": inputs,
            "preprocess": {
                "color": "RGB",
                "scale": "1/255",
                "resize": "cv2.INTER_AREA",
                **tactile_reference_entry(meta, sensor_frames or {}),
            },
            "outputs": {
                "embedding": {"onnx_name": "embedding", "dim": cfg.embed_dim},
                "heads": [{"name": h, "onnx_name": f"{h}_logits", "labels": list(labels[h])} for h, _ in cfg.heads],
            },
            "files": {},
            "training": {
                "data": meta.get("data", "unknown"),
                "metrics": metrics,
                "steps": meta.get("step"),
                "train_seconds": round(float(meta.get("elapsed_s", 0)), 1),
            },
            **({"provenance": meta["provenance"]} if "provenance" in meta else {}),
        }
    )
    return manifest.model_dump(mode="json")


def tactile_reference_entry(meta: dict[str, Any], sensor_frames: dict[str, str]) -> dict[str, Any]:
    """The manifest's `preprocess.tactile_reference`, or nothing for a model fed frames as they are."""
    trained_on = meta["inputs"]["tactile"].get("reference_sensor")
    if trained_on is None:
        if sensor_frames:
            raise ValueError(
                "--sensor-frame: this checkpoint was trained on tactile frames as they are "
                "(no --tactile-reference); it takes no sensor frames"
            )
        return {}
    return {"tactile_reference": {"mode": "subtract", "trained_on": trained_on, "frames": sensor_frames}}


def copy_sensor_frames(meta: dict[str, Any], checkpoint_dir: Path, extra: dict[str, Path], out: Path) -> dict[str, str]:
    """Copy the training sensor's no-contact frame (kept beside the checkpoint) and `extra` ones into
    `out`/sensors/ -> sensor name -> file in the bundle."""
    tactile = meta["inputs"]["tactile"]
    frames = dict(extra)
    if "reference_sensor" in tactile:
        trained_on = tactile["reference_sensor"]
        if trained_on in frames:
            raise ValueError(
                f"--sensor-frame {trained_on}: that is the training sensor, whose frame the "
                "checkpoint brings; a unit of your own goes in VITAPES_SENSOR_FRAMES at serving"
            )
        frames[trained_on] = checkpoint_dir / tactile["reference_file"]
    written = {}
    for sensor, source in sorted(frames.items()):
        if not source.is_file():
            raise ValueError(f"sensor {sensor}: no-contact frame {source} not found")
        file = f"sensors/{sensor}{source.suffix.lower()}"
        (out / "sensors").mkdir(parents=True, exist_ok=True)
        shutil.copyfile(source, out / file)
        written[sensor] = file
    return written


def export_bundle(
    model: ViTaPEs,
    meta: dict[str, Any],
    out: Path,
    name: str,
    version: str,
    references_data: Path | None = None,
    references_split: str = "test",
    per_class: int = 4,
    metrics: dict[str, float] | None = None,
    card: str | None = None,
    sensor_frames: dict[str, str] | None = None,
    half_weights: bool = False,
) -> tuple[Bundle, dict[str, Any]]:
    """Export, check, and write a complete bundle to `out`; returns the loaded bundle and a report.
    sensor_frames: as `copy_sensor_frames` wrote them into `out`. half_weights: round the model's
    weights to float16 (in place) and store them so (model_export.half_weights)."""
    from model_export.half_weights import round_to_half, store_half
    from model_export.references import build_references, unsealed_bundle, write_references

    out.mkdir(parents=True, exist_ok=True)
    rounding = round_to_half(model) if half_weights else None
    seconds = export_onnx(model, out / "model.onnx")
    stored = store_half(out / "model.onnx") if half_weights else None
    diffs = parity(model, out / "model.onnx")
    check_parity(diffs)
    logger.info("exported %s in %.1fs; parity %s", out / "model.onnx", seconds, diffs)
    manifest = manifest_for(model, meta, name, version, metrics or {}, sensor_frames)
    if references_data is not None:
        emb, ids, labels = build_references(
            unsealed_bundle(out, manifest), references_data, references_split, per_class
        )
    else:
        emb, ids, labels = np.zeros((0, model.cfg.embed_dim), np.float32), [], []
    write_references(out / "references.npz", emb, ids, labels)
    if card is not None:
        (out / "MODEL_CARD.md").write_text(card)
    elif not (out / "MODEL_CARD.md").exists():
        (out / "MODEL_CARD.md").write_text(
            f"# {name} {version}\n\nExported from a checkpoint; no evaluation recorded yet.\n"
        )
    write_manifest(out, manifest)
    bundle = load_bundle(out)
    return bundle, {
        "export_seconds": round(seconds, 2),
        "parity_max_abs": diffs,
        "onnx_bytes": (out / "model.onnx").stat().st_size,
        "references": len(ids),
        **({"half_weights": {"rounding_max_abs": rounding, **(stored or {})}} if half_weights else {}),
    }


def export_from_checkpoint(cfg: ExportConfig) -> dict[str, Any]:
    """The `export` verb: a checkpoint to a bundle at `cfg.out` (int8 added with `calib_data`); the report."""
    from model_export.quantize import quantize_bundle
    from model_export.training.checkpoints import load_checkpoint

    model, meta = load_checkpoint(cfg.checkpoint)
    metrics = json.loads(cfg.metrics.read_text()).get("manifest_metrics", {}) if cfg.metrics else {}
    frames = copy_sensor_frames(meta, cfg.checkpoint.parent, sensor_frames_of(cfg.sensor_frame), cfg.out)
    _, report = export_bundle(
        model,
        meta,
        cfg.out,
        name=cfg.name or cfg.out.name,
        version=cfg.version,
        references_data=cfg.references_data,
        references_split=cfg.references_split,
        per_class=cfg.per_class,
        metrics=metrics,
        card=cfg.card.read_text() if cfg.card else None,
        sensor_frames=frames,
        half_weights=cfg.half_weights,
    )
    if cfg.calib_data:
        report["quantize"] = quantize_bundle(cfg.out, cfg.calib_data, cfg.eval_data, method=cfg.method)
    return report


def sensor_frames_of(values: list[str]) -> dict[str, Path]:
    frames = {}
    for value in values:
        name, sep, path = value.partition("=")
        if not sep or not name or not path:
            raise SystemExit(f"--sensor-frame {value!r}: write NAME=IMAGE, e.g. gelsight_mini=mini.png")
        frames[name] = Path(path)
    return frames
