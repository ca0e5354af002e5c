"""Training: supervised multi-task (category, hardness, texture), MAE pretraining, linear probe.

Recipe after the paper (AdamW, weight decay 0.1, cosine schedule with linear warm-up, augmentations
drawn independently for the two streams, or one geometry for both where positions correspond
across the two: `tied_geometry`), bf16 autocast (on CPU oneDNN uses AMX; `device` cuda trains on a
GPU: batches are drawn on the CPU and augmented on the device, the random draws from one CPU
generator, so a seed draws the same batches and augmentations on either), safetensors checkpoints
with a JSON sidecar, resumable from the last checkpoint in the run folder.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import nn

from model_export.config import ViTaPEsConfig
from model_export.data.pairs import PairSet
from model_export.data.samples import data_is_located, load_set, normalise_stacked
from model_export.materials import CATEGORY_NAMES, TWIN_FEEL_IDS
from model_export.model import ViTaPEs
from vitapes_bundle.preprocess import InputSpec, load_rgb, normalise_batch

logger = logging.getLogger(__name__)

VISUAL_SPEC = InputSpec((224, 224), (0.485, 0.456, 0.406), (0.229, 0.224, 0.225))
# Tactile statistics used by a public reimplementation on Touch-and-Go (see PAPER.md).
TACTILE_SPEC = InputSpec((224, 224), (0.518, 0.503, 0.515), (0.139, 0.113, 0.135))
HEAD_WEIGHTS = {"category": 1.0, "hardness": 0.5, "texture": 0.5}


@dataclass
class TrainOptions:
    data: Path
    out: Path
    mode: str = "supervised"  # supervised | mae | linear_probe
    steps: int = 1000
    batch_size: int = 32
    lr: float = 1e-4
    weight_decay: float = 0.1
    warmup_steps: int = 100
    seed: int = 0
    bf16: bool = True
    threads: int = 2
    max_minutes: float = 0.0  # 0 = no wall-clock limit
    save_every: int = 200
    init: Path | None = None  # encoder weights to start from (linear probe, fine-tuning)
    tactile_sensors: int = 0  # grasp data: 2 stacks both jaws (6 channels), 1 jaw A only; 0 = the data's own
    augment: float = 1.0  # strength of the augmentations (tactile at half); 0 = none, where scale is the signal
    init_heads: bool = False  # fine-tuning: also take the heads from `init` where names and shapes match
    # Which of `init`'s transformer blocks become this model's blocks 0, 1, ... (None: the first
    # ones): a shallower model started from a deeper one, e.g. every other block.
    init_blocks: list[int] | None = None
    sensor_aug: float = 0.0  # probability per pair of a random sensor look for the tactile frame
    # One crop, flip and rotation per pair for both streams, where a camera location and a tactile
    # location correspond (`synth --located-touch`): independent flips would mirror the contact
    # against the camera view in half the pairs. None = the data's synth.json decides.
    tied_geometry: bool | None = None
    # A curriculum for located data: the first `twins_first` steps draw only pairs of the categories
    # whose feel has a twin (materials.TWIN_FEEL_IDS), where only the contact's place gives the label,
    # so the alignment is all there is to learn; the other categories would otherwise take the budget.
    twins_first: int = 0
    # The training sensor's no-contact frame (an image file): tactile frames are fed as the difference
    # frame - reference (vitapes_bundle/preprocess.py); `sensor` names it (default: the data's synth.json).
    tactile_reference: Path | None = None
    sensor: str = ""
    progress: bool = True
    device: str = "cpu"  # where the model and the batches go: cpu, cuda or cuda:N (bf16 autocast there)
    teacher: Path | None = None  # a checkpoint to distil from (supervised mode): its soft labels join the loss
    distill_weight: float = 0.5
    distill_temperature: float = 2.0
    # The teacher's CLS embedding too: this weight times (1 - cosine) of the two joins the loss, so
    # that the student answers as its teacher does (zero-shot matching compares embeddings).
    distill_embedding_weight: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)


def specs_for(cfg: ViTaPEsConfig) -> tuple[InputSpec, InputSpec]:
    size = (cfg.img_size, cfg.img_size)
    return (InputSpec(size, VISUAL_SPEC.mean, VISUAL_SPEC.std), InputSpec(size, TACTILE_SPEC.mean, TACTILE_SPEC.std))


def lr_at(step: int, opts: TrainOptions) -> float:
    """Linear warm-up, then cosine decay to 1% of the peak."""
    if step < opts.warmup_steps:
        return opts.lr * (step + 1) / opts.warmup_steps
    progress = (step - opts.warmup_steps) / max(1, opts.steps - opts.warmup_steps)
    return opts.lr * (0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * min(1.0, progress))))


def augment(
    x: torch.Tensor, gen: torch.Generator, strength: float = 1.0, geometry: torch.Tensor | None = None
) -> torch.Tensor:
    """Random resized crop, flip, small rotation, brightness/contrast: (B, C, H, W) -> same.

    Parameters are drawn per sample; called once per stream, so the two streams get independent
    draws, unless `geometry` (`draw_geometry`'s) is given: then that warp, and only the photometric
    draws are this call's. The draws come from `gen` on the CPU, whatever the device of x, so a
    seed augments alike on either (the augmentation functions below do the same)."""
    B = x.shape[0]
    theta = geometry if geometry is not None else draw_geometry(B, gen, strength)
    grid = F.affine_grid(theta.to(x.device), list(x.shape), align_corners=False)
    x = F.grid_sample(x, grid, mode="bilinear", padding_mode="reflection", align_corners=False)
    gain = (1 + (torch.rand(B, 1, 1, 1, generator=gen) - 0.5) * 0.4 * strength).to(x.device)
    bias = ((torch.rand(B, 1, 1, 1, generator=gen) - 0.5) * 0.4 * strength).to(x.device)
    return x * gain + bias


def draw_geometry(batch: int, gen: torch.Generator, strength: float = 1.0) -> torch.Tensor:
    """One affine warp per sample (B, 2, 3) in normalised coordinates, for `augment(geometry=)`."""
    u = torch.rand(batch, 6, generator=gen)
    scale = 1.0 - 0.3 * strength * u[:, 0]  # crop 70-100% of the side
    angle = (u[:, 1] - 0.5) * 0.5 * strength  # +-0.25 rad
    flip = torch.where(u[:, 2] < 0.5, -1.0, 1.0)
    tx, ty = (u[:, 3] - 0.5) * (1 - scale) * 2, (u[:, 4] - 0.5) * (1 - scale) * 2
    cos, sin = torch.cos(angle) * scale, torch.sin(angle) * scale
    return torch.stack([torch.stack([cos * flip, -sin, tx], 1), torch.stack([sin * flip, cos, ty], 1)], 1)


def background_estimate(tactile_u8: np.ndarray, spec: InputSpec, max_frames: int = 256, seed: int = 0) -> torch.Tensor:
    """The sensor's no-contact frame, estimated as the per-pixel median of training frames.

    Contacts fall at different places in different frames, so the median keeps the background
    (gel, markers, illumination). (N, H, W, 3) uint8 -> (1, 3, H, W) normalised with `spec`."""
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(tactile_u8), size=min(max_frames, len(tactile_u8)), replace=False)
    median = torch.from_numpy(tactile_u8[np.sort(pick)]).median(dim=0).values.numpy()  # (H, W, 3)
    return torch.from_numpy(normalise_batch(median[None], spec))


def reference_spec(
    tactile_u8: np.ndarray, reference: np.ndarray, spec: InputSpec, max_frames: int = 512, seed: int = 0
) -> InputSpec:
    """`spec` subtracting `reference`, with the mean and std of the difference (on the [0, 1] scale)
    measured per channel over up to `max_frames` training frames, so the model's inputs stay standardised."""
    rng = np.random.default_rng(seed)
    pick = np.sort(rng.choice(len(tactile_u8), size=min(max_frames, len(tactile_u8)), replace=False))
    diff = (tactile_u8[pick].astype(np.float32) - reference.astype(np.float32)) / 255.0
    mean = tuple(round(float(m), 5) for m in diff.mean(axis=(0, 1, 2)))
    std = tuple(round(float(s), 5) for s in diff.std(axis=(0, 1, 2)))
    return InputSpec(spec.size, mean, std, spec.decode).with_reference(reference)  # type: ignore[arg-type]


def smooth_field(
    batch: int, hw: tuple[int, int], gen: torch.Generator, cells: int = 3, device: torch.device | str = "cpu"
) -> torch.Tensor:
    """Per-sample, per-channel low-frequency noise on about [-1, 1]: (batch, 3, H, W) on `device`."""
    coarse = torch.rand(batch, 3, cells, cells + 1, generator=gen) * 2 - 1
    return F.interpolate(coarse.to(device), size=hw, mode="bicubic", align_corners=True)


def sensor_augment(
    t: torch.Tensor, background: torch.Tensor, spec: InputSpec, gen: torch.Generator, p: float
) -> torch.Tensor:
    """A random other sensor's look for a fraction p of normalised tactile frames (B, 3, H, W).

    Two sensors built alike differ in their no-contact frame (the gel's colour and illumination,
    uneven across the frame) and in their colour response to the same indentation. The frame is
    split into background (the training sensor's, estimated by `background_estimate`) and contact
    signal; the background gets a random per-channel gain and offset plus a smooth uneven field,
    the signal a random 3x3 colour response (per-channel gains over 0.5-3x, with cross-talk)."""
    B, _, H, W = t.shape
    mean = torch.tensor(spec.mean, dtype=t.dtype, device=t.device).reshape(1, 3, 1, 1)
    std = torch.tensor(spec.std, dtype=t.dtype, device=t.device).reshape(1, 3, 1, 1)
    bg = background.to(t.device) * std + mean  # (1, 3, H, W) on [0, 1]
    signal = random_colour_response((t * std + mean) - bg, gen)  # (B, 3, H, W)
    u = torch.rand(B, 9, generator=gen).to(t.device)
    bg_gain = (0.6 + 0.6 * u[:, 3:6]).reshape(B, 3, 1, 1)
    bg_shift = (-0.25 + 0.35 * u[:, 6:9]).reshape(B, 3, 1, 1)
    uneven = smooth_field(B, (H, W), gen, device=t.device) * 0.15 * torch.rand(B, 1, 1, 1, generator=gen).to(t.device)
    new = ((bg * bg_gain + bg_shift + uneven + signal).clamp(0, 1) - mean) / std
    chosen = (torch.rand(B, 1, 1, 1, generator=gen) < p).to(t.device, t.dtype)
    return chosen * new + (1 - chosen) * t


def random_colour_response(
    signal: torch.Tensor, gen: torch.Generator, cross_talk: float = 0.4, permute: bool = False
) -> torch.Tensor:
    """A (B, 3, H, W) colour signal through a random 3x3 response per sample: per-channel gains
    log-uniform over 0.5-3x, cross-talk between channels up to `cross_talk` of a gain (either sign),
    and with `permute` the channels in a random order (another sensor's LEDs placed otherwise)."""
    B = signal.shape[0]
    u = torch.rand(B, 3, generator=gen)
    gains = torch.exp(math.log(0.5) + (math.log(3.0) - math.log(0.5)) * u)  # (B, 3)
    cross = (torch.rand(B, 3, 3, generator=gen) - 0.5) * 2 * cross_talk * (1 - torch.eye(3))
    response = torch.diag_embed(gains) + cross * gains[:, None, :]  # (B, 3, 3)
    if permute:
        order = torch.argsort(torch.rand(B, 3, generator=gen), dim=1)
        response = torch.eye(3)[order] @ response
    return torch.einsum("bij,bjhw->bihw", response.to(signal.device, signal.dtype), signal)


def reference_augment(t: torch.Tensor, spec: InputSpec, gen: torch.Generator, p: float) -> torch.Tensor:
    """A random other sensor's look for a fraction p of normalised difference frames (B, 3, H, W).

    With the sensor's own no-contact frame subtracted (`reference_spec`), what differs between two
    sensors is the colour response to the same indentation: a random 3x3 response with the channels
    in a random order and strong cross-talk (`random_colour_response`: the LEDs' colours and places
    differ from one sensor design to another), plus a small per-channel offset and uneven field for
    what the subtraction leaves (illumination drift, the frame's overall gain)."""
    B, _, H, W = t.shape
    mean = torch.tensor(spec.mean, dtype=t.dtype, device=t.device).reshape(1, 3, 1, 1)
    std = torch.tensor(spec.std, dtype=t.dtype, device=t.device).reshape(1, 3, 1, 1)
    signal = random_colour_response(t * std + mean, gen, cross_talk=0.8, permute=True)
    offset = ((torch.rand(B, 3, 1, 1, generator=gen) - 0.5) * 0.06).to(t.device)
    uneven = smooth_field(B, (H, W), gen, device=t.device) * 0.03 * torch.rand(B, 1, 1, 1, generator=gen).to(t.device)
    new = (signal + offset + uneven - mean) / std
    chosen = (torch.rand(B, 1, 1, 1, generator=gen) < p).to(t.device, t.dtype)
    return chosen * new + (1 - chosen) * t


def augment_pair(
    v: torch.Tensor,
    t: torch.Tensor,
    background: torch.Tensor | None,
    tactile: InputSpec,
    gen: torch.Generator,
    opts: TrainOptions,
) -> tuple[torch.Tensor, torch.Tensor]:
    """A batch's augmentations: the sensor look first (a background, where there is one, is aligned
    with the frame only before the geometric augmentation), then each stream's own draws (with
    `opts.tied_geometry`, one warp for both: the camera's, which keeps the contact where the
    camera sees the touched point)."""
    if background is not None:
        t = sensor_augment(t, background, tactile, gen, opts.sensor_aug)
    elif opts.sensor_aug > 0:  # difference frames (--tactile-reference)
        t = reference_augment(t, tactile, gen, opts.sensor_aug)
    if opts.augment > 0 and opts.tied_geometry:
        warp = draw_geometry(v.shape[0], gen, opts.augment)
        v, t = augment(v, gen, opts.augment, warp), augment(t, gen, 0.5 * opts.augment, warp)
    elif opts.augment > 0:
        v, t = augment(v, gen, opts.augment), augment(t, gen, strength=0.5 * opts.augment)
    return v, t


class PairBatches:
    """Shuffled mini-batches of normalised tensors from uint8 arrays held in memory."""

    def __init__(
        self,
        visual: np.ndarray,
        tactile: np.ndarray,
        labels: dict[str, np.ndarray],
        specs: tuple[InputSpec, InputSpec],
        batch_size: int,
        seed: int,
        pool: np.ndarray | None = None,
    ) -> None:
        self.visual, self.tactile, self.labels = visual, tactile, labels
        self.specs, self.batch_size = specs, batch_size
        self.rng = np.random.default_rng(seed)
        self.pool = np.arange(len(visual)) if pool is None else pool  # the pairs drawn from
        self.order = np.empty(0, np.int64)

    def next(self) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        if len(self.order) < self.batch_size:
            self.order = np.concatenate([self.order, self.rng.permutation(self.pool)])
        idx, self.order = self.order[: self.batch_size], self.order[self.batch_size :]
        v = torch.from_numpy(normalise_batch(self.visual[idx], self.specs[0]))
        t = torch.from_numpy(normalise_stacked(self.tactile[idx], self.specs[1]))
        return v, t, {k: torch.from_numpy(a[idx]) for k, a in self.labels.items()}


# -- checkpoints ------------------------------------------------------------------------------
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


# -- the loop ---------------------------------------------------------------------------------
@dataclass
class Teacher:
    """A trained model whose soft labels the student learns too (knowledge distillation, Hinton et
    al. 2015): its own tactile normalisation, since the two may have been fitted to different data."""

    model: ViTaPEs
    tactile_shift: torch.Tensor  # (1, C, 1, 1): teacher_input = student_input * scale + shift
    tactile_scale: torch.Tensor
    weight: float  # of the distillation term; the labels' cross-entropy gets 1 - weight
    temperature: float
    embedding_weight: float = 0.0  # of 1 - cosine(student embedding, teacher embedding), added

    def logits(self, v: torch.Tensor, t: torch.Tensor) -> dict[str, torch.Tensor]:
        with torch.no_grad():
            return self.model(v, t * self.tactile_scale + self.tactile_shift)


def load_teacher(path: Path, student_tactile: InputSpec, opts: TrainOptions, device: torch.device) -> Teacher:
    """`path` (a checkpoint; `from-onnx` makes one from a bundle) as a frozen teacher on `device`."""
    model, meta = load_checkpoint(path)
    own = meta["inputs"]["tactile"]
    s_mean, s_std = torch.tensor(student_tactile.mean), torch.tensor(student_tactile.std)
    t_mean, t_std = torch.tensor(own["mean"]), torch.tensor(own["std"])
    # student x = (d - s_mean) / s_std, teacher wants (d - t_mean) / t_std of the same difference d
    scale, shift = s_std / t_std, (s_mean - t_mean) / t_std
    model.requires_grad_(False)
    return Teacher(
        model.to(device).eval(),
        shift.reshape(1, -1, 1, 1).to(device),
        scale.reshape(1, -1, 1, 1).to(device),
        opts.distill_weight,
        opts.distill_temperature,
        opts.distill_embedding_weight,
    )


def distillation_loss(
    student: dict[str, torch.Tensor], teacher: dict[str, torch.Tensor], heads: Iterable[str], temperature: float
) -> torch.Tensor:
    """KL(teacher || student) of each head's softened distribution, times T^2 (gradients keep their
    scale across temperatures), summed with the heads' weights."""
    total = torch.zeros(())
    for name in heads:
        log_p = F.log_softmax(student[name].float() / temperature, dim=-1)
        q = F.softmax(teacher[name].float() / temperature, dim=-1)
        total = total + HEAD_WEIGHTS.get(name, 1.0) * F.kl_div(log_p, q, reduction="batchmean") * temperature**2
    return total


def embedding_loss(student: torch.Tensor, teacher: torch.Tensor) -> torch.Tensor:
    """Mean of 1 - cosine between the student's and the teacher's embeddings (B, D) (0: the same
    directions); the two models must have the same width."""
    if student.shape != teacher.shape:
        raise ValueError(
            "embedding distillation needs the teacher's width: "
            f"student {tuple(student.shape)}, teacher {tuple(teacher.shape)}"
        )
    return (1 - F.cosine_similarity(student.float(), teacher.float(), dim=-1)).mean()


def supervised_loss(
    model: ViTaPEs, v: torch.Tensor, t: torch.Tensor, y: dict[str, torch.Tensor], teacher: Teacher | None = None
) -> tuple[torch.Tensor, dict[str, float]]:
    out = model(v, t)
    losses = {name: F.cross_entropy(out[name].float(), y[name]) for name in model.heads}
    total = sum(HEAD_WEIGHTS.get(n, 1.0) * loss for n, loss in losses.items())
    if teacher is not None:
        taught = teacher.logits(v, t)
        soft = distillation_loss(out, taught, model.heads, teacher.temperature)
        total = (1 - teacher.weight) * total + teacher.weight * soft
        if teacher.embedding_weight:
            total = total + teacher.embedding_weight * embedding_loss(out["embedding"], taught["embedding"])
    first = next(iter(model.heads))  # the primary head: category by default, grasp for grasps
    acc = (out[first].argmax(-1) == y[first]).float().mean().item()
    assert isinstance(total, torch.Tensor)
    return total, {"loss": total.item(), "acc": acc}


def resolve_tied_geometry(opts: TrainOptions) -> TrainOptions:
    """`tied_geometry` None -> whether the data's synth.json says located touch."""
    if opts.tied_geometry is not None:
        return opts
    tied = data_is_located(opts.data)
    if tied:
        logger.info("located-touch data (synth.json): one crop, flip and rotation per pair for both streams")
    return dataclasses.replace(opts, tied_geometry=tied)


def train(cfg: ViTaPEsConfig, opts: TrainOptions) -> Path:
    """Run (or resume) training; returns the path of the final checkpoint (without suffix)."""
    from tqdm import tqdm

    from model_export import mae

    torch.set_num_threads(opts.threads)
    torch.manual_seed(opts.seed)
    specs = specs_for(cfg)
    data = load_set(opts.data, "train", specs[0].size, opts.tactile_sensors)
    reference: dict[str, str] = {}
    if opts.tactile_reference is not None:
        specs, reference = with_tactile_reference(specs, data, opts)
    cfg = fit_to_data(cfg, data)
    opts = resolve_tied_geometry(opts)
    batches = PairBatches(data.visual_or_blank(), data.tactile, data.labels, specs, opts.batch_size, opts.seed)
    twin_batches = twin_pairs(data, specs, opts) if opts.twins_first > 0 else None
    module: nn.Module
    if opts.mode == "mae":
        module = mae.MaskedAutoencoder(cfg, **opts.extra)
    else:
        module = ViTaPEs(cfg)
        if opts.init is not None:
            transfer_encoder(module, load_checkpoint(opts.init)[0], heads=opts.init_heads, blocks=opts.init_blocks)
        module.set_tactile_normalisation(specs[1].mean, specs[1].std)  # the token pruning's energy, if on
    device = torch.device(opts.device)
    module.to(device)
    teacher = load_teacher(opts.teacher, specs[1], opts, device) if opts.teacher is not None else None
    params = trainable_parameters(module, opts.mode)
    optimizer = torch.optim.AdamW(params, lr=opts.lr, weight_decay=opts.weight_decay, betas=(0.9, 0.95))
    meta = {
        "config": cfg.to_dict(),
        "mode": opts.mode,
        "data": str(opts.data),
        "labels": {head: data.label_names[head] for head, _ in cfg.heads},
        "inputs": {"visual": specs[0].describe(), "tactile": {**specs[1].describe(), **reference}},
        "options": {k: str(v) for k, v in opts.__dict__.items()},
    }
    if opts.sensor_aug > 0 and data.tactile.shape[-1] != 3:
        raise ValueError("--sensor-aug needs one 3-channel tactile frame per pair")
    background = None
    if opts.sensor_aug > 0 and opts.tactile_reference is None:
        background = background_estimate(data.tactile, specs[1], seed=opts.seed).to(device)
    start_step, elapsed_before = resume(opts.out / "last", module, optimizer)
    gen = torch.Generator().manual_seed(opts.seed + start_step)
    module.train()
    t0 = time.perf_counter()
    bar = tqdm(
        range(start_step, opts.steps),
        initial=start_step,
        total=opts.steps,
        desc=opts.mode,
        unit="step",
        disable=not opts.progress,
    )
    done = start_step  # steps completed
    for step in bar:
        for group in optimizer.param_groups:
            group["lr"] = lr_at(step, opts)
        v, t, y = (twin_batches if twin_batches is not None and step < opts.twins_first else batches).next()
        v, t, y = v.to(device), t.to(device), {k: a.to(device) for k, a in y.items()}
        v, t = augment_pair(v, t, background, specs[1], gen, opts)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=opts.bf16):
            if opts.mode == "mae":
                loss = module(v, t)
                stats = {"loss": loss.item()}
            else:
                loss, stats = supervised_loss(module, v, t, y, teacher)  # type: ignore[arg-type]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(params, 1.0)
        optimizer.step()
        done = step + 1
        elapsed = elapsed_before + time.perf_counter() - t0
        bar.set_postfix(
            loss=f"{stats['loss']:.3f}",
            acc=f"{stats.get('acc', 0):.2f}",
            pairs_s=f"{(step + 1 - start_step) * opts.batch_size / (time.perf_counter() - t0):.1f}",
        )
        if (step + 1) % 20 == 0:
            logger.info(
                "step %d loss %.4f acc %.3f lr %.2e elapsed %.0fs",
                step + 1,
                stats["loss"],
                stats.get("acc", 0.0),
                lr_at(step, opts),
                elapsed,
            )
        out_of_time = opts.max_minutes > 0 and elapsed > opts.max_minutes * 60
        if (step + 1) % opts.save_every == 0 or step + 1 == opts.steps or out_of_time:
            save_checkpoint(opts.out / "last", module, {**meta, "step": step + 1, "elapsed_s": elapsed}, optimizer)
        if out_of_time:
            logger.warning("wall-clock budget of %.0f min reached at step %d", opts.max_minutes, step + 1)
            break
    final = opts.out / "final"
    save_checkpoint(final, module, {**meta, "step": done, "elapsed_s": elapsed_before + time.perf_counter() - t0})
    return final


def twin_pairs(data: PairSet, specs: tuple[InputSpec, InputSpec], opts: TrainOptions) -> PairBatches:
    """Batches of only the twin-feel categories' pairs (`TrainOptions.twins_first`)."""
    if tuple(data.label_names.get("category", ())) != CATEGORY_NAMES:
        raise ValueError("--twins-first needs the generator's 20 categories (`synth` data)")
    pool = np.flatnonzero(np.isin(data.labels["category"], TWIN_FEEL_IDS))
    if len(pool) < opts.batch_size:
        raise ValueError(
            f"--twins-first: {opts.data} has {len(pool)} pairs of twin-feel categories, "
            f"fewer than a batch ({opts.batch_size})"
        )
    return PairBatches(
        data.visual_or_blank(), data.tactile, data.labels, specs, opts.batch_size, opts.seed + 1, pool=pool
    )


def with_tactile_reference(
    specs: tuple[InputSpec, InputSpec], data: PairSet, opts: TrainOptions
) -> tuple[tuple[InputSpec, InputSpec], dict[str, str]]:
    """The specs with the tactile one subtracting the training sensor's no-contact frame, and what the
    checkpoint records of it. The frame's file is copied into the run folder, where export finds it."""
    assert opts.tactile_reference is not None
    if data.tactile.shape[-1] != 3:
        raise ValueError("--tactile-reference needs one 3-channel tactile frame per pair")
    sensor = opts.sensor or data.sensor or "default"
    raw = opts.tactile_reference.read_bytes()
    frame = load_rgb(raw, specs[1])
    opts.out.mkdir(parents=True, exist_ok=True)
    copy = opts.out / f"tactile_reference_{sensor}{opts.tactile_reference.suffix.lower()}"
    copy.write_bytes(raw)
    spec = reference_spec(data.tactile, frame, specs[1], seed=opts.seed)
    logger.info(
        "tactile frames minus %s's no-contact frame %s: mean %s std %s",
        sensor,
        opts.tactile_reference,
        spec.mean,
        spec.std,
    )
    return (specs[0], spec), {"reference_sensor": sensor, "reference_file": copy.name}


def fit_to_data(cfg: ViTaPEsConfig, data: PairSet) -> ViTaPEsConfig:
    """The heads and tactile channels the data calls for (grasps: one `grasp` head, 6 channels).

    Touch-and-Go data keeps the configured heads (category, hardness, texture by default)."""
    heads = tuple((head, len(data.label_names[head])) for head in data.labels)
    if {h for h, _ in cfg.heads} == set(data.labels):
        heads = cfg.heads
    return dataclasses.replace(cfg, heads=heads, tactile_channels=data.tactile_channels)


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


def trainable_parameters(module: nn.Module, mode: str) -> list[nn.Parameter]:
    """Linear probe: only the heads learn; the encoder is frozen."""
    if mode == "linear_probe":
        assert isinstance(module, ViTaPEs)
        for name, p in module.named_parameters():
            p.requires_grad = name.startswith("heads.")
    return [p for p in module.parameters() if p.requires_grad]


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
