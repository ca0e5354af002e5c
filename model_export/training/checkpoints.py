"""Checkpoints: safetensors weights with a JSON sidecar, resume, and starting from another model.

`<path>.safetensors` holds the weights, `<path>.json` the config, labels, inputs, step and
provenance, `<path>.optim.pt` the optimiser's state for resume.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from model_export.config import ViTaPEsConfig
from model_export.model import ViTaPEs

logger = logging.getLogger(__name__)


def save_checkpoint(
    path: Path, model: nn.Module, meta: dict[str, Any], optimizer: torch.optim.Optimizer | None = None
) -> None:
    """`<path>.safetensors` (weights) + `<path>.json` (config, labels, step) [+ `<path>.optim.pt`]."""
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    save_file(state, str(path.with_suffix(".safetensors")))
    path.with_suffix(".json").write_text(json.dumps(meta, indent=2))
    if optimizer is not None:
        torch.save(optimizer.state_dict(), path.with_suffix(".optim.pt"))


def load_checkpoint(path: Path) -> tuple[ViTaPEs, dict[str, Any]]:
    """A supervised checkpoint (`.safetensors` + `.json`) -> model in eval mode and its metadata."""
    path = path.with_suffix("")
    meta = json.loads(path.with_suffix(".json").read_text())
    model = ViTaPEs(ViTaPEsConfig.from_dict(meta["config"]))
    state = load_file(str(path.with_suffix(".safetensors")))
    if meta.get("mode") == "mae":  # keep the encoder, drop the reconstruction decoder
        state = {k[len("encoder.") :]: v for k, v in state.items() if k.startswith("encoder.")}
    missing, unexpected = model.load_state_dict(state, strict=False)
    if unexpected or [m for m in missing if not m.startswith("heads.")]:
        raise ValueError(
            f"{path}: checkpoint does not match its config (missing {missing[:3]}, unexpected {unexpected[:3]})"
        )
    return model.eval(), meta


def resume(last: Path, module: nn.Module, optimizer: torch.optim.Optimizer) -> tuple[int, float]:
    """Load `last` if it exists: returns (step to continue from, seconds already spent)."""
    if not last.with_suffix(".safetensors").exists():
        return 0, 0.0
    module.load_state_dict(load_file(str(last.with_suffix(".safetensors"))))
    if last.with_suffix(".optim.pt").exists():
        optimizer.load_state_dict(torch.load(last.with_suffix(".optim.pt"), map_location="cpu", weights_only=True))
    meta = json.loads(last.with_suffix(".json").read_text())
    logger.info("resuming from %s at step %d", last, meta["step"])
    return int(meta["step"]), float(meta.get("elapsed_s", 0.0))


def transfer_encoder(module: ViTaPEs, encoder: ViTaPEs, heads: bool = False, blocks: list[int] | None = None) -> None:
    """Start `module` from a pretrained encoder's weights (the heads stay fresh unless `heads`:
    fine-tuning, then every head whose name and shape match is taken too).

    A 3-channel tactile patch embedding is inflated to 6 channels for two stacked sensors: the
    weights are split over the two frames (halved), so two identical frames embed as one did.
    `blocks` picks the encoder's transformer blocks that become the module's, in order."""
    own = module.state_dict()
    state = {
        k: v
        for k, v in picked_blocks(encoder, len(module.blocks), blocks).items()
        if not k.startswith("heads.") or (heads and k in own and own[k].shape == v.shape)
    }
    key = "patch_tactile.proj.weight"
    want = module.state_dict()[key].shape
    if key in state and state[key].shape != want:
        if want[1] != 2 * state[key].shape[1]:
            raise ValueError(f"cannot map a {state[key].shape[1]}-channel tactile encoder onto {want[1]} channels")
        state[key] = torch.cat([state[key], state[key]], dim=1) / 2
    mismatched = [k for k, v in state.items() if k in module.state_dict() and module.state_dict()[k].shape != v.shape]
    if mismatched:
        raise ValueError(f"--init encoder does not match the model ({mismatched[:3]}): same preset and image size?")
    module.load_state_dict(state, strict=False)


def picked_blocks(encoder: ViTaPEs, depth: int, blocks: list[int] | None) -> dict[str, torch.Tensor]:
    """The encoder's state with its blocks `blocks` renumbered 0, 1, ... (None: as they are, so the
    module takes the first ones it has)."""
    if blocks is None:
        return encoder.state_dict()
    have = len(encoder.blocks)
    if len(blocks) != depth or not all(0 <= b < have for b in blocks):
        raise ValueError(f"--init-blocks must name {depth} of the --init encoder's blocks 0-{have - 1}, got {blocks}")
    state = {k: v for k, v in encoder.state_dict().items() if not k.startswith("blocks.")}
    for new, old in enumerate(blocks):
        prefix = f"blocks.{old}."
        state.update(
            {f"blocks.{new}.{k[len(prefix) :]}": v for k, v in encoder.state_dict().items() if k.startswith(prefix)}
        )
    return state
