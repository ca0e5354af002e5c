"""Load a bundle's model.onnx back into the torch ViTaPEs: a checkpoint to fine-tune from.

The exporter keeps the torch state-dict names for every initializer except the Linear weights, which
it stores transposed under anonymous names (`onnx::MatMul_695`) as the right operand of a MatMul.
Each such MatMul feeds one Add whose other operand is the named bias (`model.stem.0.bias`), so the
weight's name is the bias's with `.weight`, and its value is the initializer transposed. The
rebuilt model is checked against ONNX Runtime on random inputs before it is written. A model that
was never trained has identical zero biases, which the exporter stores once: it cannot be read back
(and need not be: fine-tune from a trained bundle).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import logging
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import torch
from onnx import numpy_helper

from model_export.config import ViTaPEsConfig
from model_export.half_weights import expand_half
from model_export.model import ViTaPEs

logger = logging.getLogger(__name__)

PREFIX = "model."  # the export wrapper holds the network as `.model`
PARITY_TOLERANCE = 1e-4


def onnx_state_dict(proto: onnx.ModelProto) -> dict[str, torch.Tensor]:
    """Initializers of an exported ViTaPEs -> the torch state dict (names without the wrapper prefix)."""
    inits = {t.name: numpy_helper.to_array(t) for t in proto.graph.initializer}
    consumers: dict[str, list[onnx.NodeProto]] = {}
    for node in proto.graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    state = {k[len(PREFIX) :]: torch.from_numpy(v.copy()) for k, v in inits.items() if k.startswith(PREFIX)}
    for node in proto.graph.node:
        if node.op_type != "MatMul" or node.input[1] not in inits or node.input[1].startswith(PREFIX):
            continue
        adds = [n for n in consumers.get(node.output[0], []) if n.op_type == "Add"]
        biases = [i for n in adds for i in n.input if i.startswith(PREFIX) and i.endswith(".bias")]
        if len(biases) != 1:
            raise ValueError(f"cannot name the weight {node.input[1]}: its MatMul feeds biases {biases}")
        weight = biases[0][len(PREFIX) : -len(".bias")] + ".weight"
        state[weight] = torch.from_numpy(inits[node.input[1]].T.copy())
    return state


def config_of(architecture: dict[str, Any], heads: list[dict[str, Any]]) -> ViTaPEsConfig:
    """The manifest's architecture and heads -> the model configuration."""
    keys = (
        "preset",
        "img_size",
        "patch_size",
        "embed_dim",
        "depth",
        "num_heads",
        "stem_hidden",
        "local_pe",
        "global_pe",
        "stem",
        "modalities",
        "tactile_channels",
        "sinusoid_scale",
        "tactile_keep",
        "attentive_keep",
        "attentive_from",
        "attentive_fuse",
        "merge_tokens",
    )
    fields = {k: architecture[k] for k in keys if k in architecture}
    return ViTaPEsConfig(**fields, heads=tuple((h["name"], len(h["labels"])) for h in heads))


def load_bundle_model(bundle: Path) -> tuple[ViTaPEs, dict[str, Any]]:
    """Bundle folder -> (torch model in eval mode, its manifest); raises if ONNX Runtime disagrees."""
    manifest = json.loads((bundle / "manifest.json").read_text())
    cfg = config_of(manifest["architecture"], manifest["outputs"]["heads"])
    model = ViTaPEs(cfg)
    state = onnx_state_dict(expand_half(onnx.load(str(bundle / "model.onnx"))))  # weights stored half, if so
    expected = set(model.state_dict())
    if set(state) != expected:
        raise ValueError(
            f"{bundle / 'model.onnx'}: weights do not match the manifest's architecture "
            f"(missing {sorted(expected - set(state))[:3]}, extra {sorted(set(state) - expected)[:3]})"
        )
    model.load_state_dict(state)
    return model.eval(), manifest


def with_pruning(model: ViTaPEs, pruning: dict[str, int], tactile_input: dict[str, Any]) -> ViTaPEs:
    """The same weights in a model with other token pruning (config fields tactile_keep,
    attentive_keep, attentive_from, attentive_fuse, merge_tokens; 0 keeps every token)."""
    pruned = ViTaPEs(dataclasses.replace(model.cfg, **pruning))
    state = {k: v for k, v in model.state_dict().items() if not k.startswith("tactile_")}
    pruned.load_state_dict(state, strict=False)
    pruned.set_tactile_normalisation(tactile_input["mean"], tactile_input["std"])
    return pruned.eval()


def parity_with_onnx(model: ViTaPEs, onnx_path: Path, batch: int = 3, seed: int = 0) -> float:
    """Max abs difference between the rebuilt torch model and ONNX Runtime over every output; torch
    in float64, the exact answer, as export's parity (a merging model's near ties flip in float32)."""
    cfg = model.cfg
    gen = torch.Generator().manual_seed(seed)
    v = torch.randn(batch, cfg.visual_channels, cfg.img_size, cfg.img_size, generator=gen)
    t = torch.randn(batch, cfg.tactile_channels, cfg.img_size, cfg.img_size, generator=gen)
    with torch.no_grad():
        out = {k: o.float() for k, o in copy.deepcopy(model).double()(v.double(), t.double()).items()}
    session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    got = dict(
        zip(
            [o.name for o in session.get_outputs()],
            session.run(None, {"visual": v.numpy(), "tactile": t.numpy()}),
            strict=True,
        )
    )
    ref = {"embedding": out["embedding"], **{f"{h}_logits": out[h] for h in model.heads}}
    return max(float(np.abs(ref[name].numpy() - got[name]).max()) for name in ref)


def checkpoint_from_bundle(bundle: Path, out: Path, pruning: dict[str, int] | None = None) -> dict[str, Any]:
    """Write `<out>.safetensors` + `<out>.json`, a checkpoint `train --init` and `export` read.

    `pruning` (config fields tactile_keep, attentive_keep, attentive_from, attentive_fuse, merge_tokens)
    switches token pruning on or off over the same weights."""
    from model_export.training.checkpoints import save_checkpoint

    model, manifest = load_bundle_model(bundle)
    diff = parity_with_onnx(model, bundle / "model.onnx")
    if diff > PARITY_TOLERANCE:
        raise RuntimeError(f"rebuilt model differs from {bundle / 'model.onnx'} by {diff:.2e} (> {PARITY_TOLERANCE})")
    if pruning:
        model = with_pruning(model, pruning, manifest["inputs"]["tactile"])
    inputs = {
        m: {
            "size": list(manifest["inputs"][m]["size"]),
            "mean": list(manifest["inputs"][m]["mean"]),
            "std": list(manifest["inputs"][m]["std"]),
        }
        for m in ("visual", "tactile")
    }
    if reference := manifest["preprocess"].get("tactile_reference"):  # difference frames: keep the frame
        frame = bundle / reference["frames"][reference["trained_on"]]
        copy = out.parent / f"{out.name}.tactile_reference_{reference['trained_on']}{frame.suffix}"
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(frame, copy)
        inputs["tactile"].update(reference_sensor=reference["trained_on"], reference_file=copy.name)
    meta = {
        "config": model.cfg.to_dict(),
        "mode": "supervised",
        "data": manifest.get("training", {}).get("data", "unknown"),
        "labels": {h["name"]: h["labels"] for h in manifest["outputs"]["heads"]},
        "inputs": inputs,
        "step": manifest.get("training", {}).get("steps", 0),
        "elapsed_s": manifest.get("training", {}).get("train_seconds") or 0,  # a re-export keeps the record
        "source": {
            "bundle": str(bundle),
            "version": manifest["version"],
            "model.onnx sha256": manifest["files"]["model.onnx"]["sha256"],
        },
    }
    save_checkpoint(out, model, meta)
    logger.info(
        "wrote %s from %s %s; max abs difference to ONNX Runtime %.2e", out, manifest["name"], manifest["version"], diff
    )
    return {"checkpoint": str(out.with_suffix(".safetensors")), "parity_max_abs": diff}
