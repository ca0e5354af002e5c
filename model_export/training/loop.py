"""The training loop: supervised multi-task, MAE pretraining, linear probe.

Recipe after the paper (AdamW, weight decay 0.1, cosine schedule with linear warm-up, augmentations
drawn independently for the two streams, or one geometry for both where positions correspond
across the two: `tied_geometry`), bf16 autocast (on CPU oneDNN uses AMX; `device` cuda trains on a
GPU: batches are drawn on the CPU and augmented on the device, the random draws from one CPU
generator, so a seed draws the same batches and augmentations on either), resumable from the last
checkpoint in the run folder.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from model_export.cli.typed import write_config
from model_export.config import ViTaPEsConfig
from model_export.data.pairs import PairSet
from model_export.data.samples import data_is_located, load_set
from model_export.heads import loss_weight
from model_export.model import ViTaPEs
from model_export.training import distributed
from model_export.training.augment import Draws, augment_pair
from model_export.training.batches import PairBatches, twin_pairs
from model_export.training.checkpoints import load_checkpoint, resume, save_checkpoint, transfer_encoder
from model_export.training.distill import Teacher, distillation_loss, embedding_loss, load_teacher
from model_export.training.evaluation import top1_by_head
from model_export.training.inputs import background_estimate, specs_for, with_tactile_reference
from model_export.training.options import TrainConfig
from model_export.training.provenance import provenance
from model_export.training.scalars import ScalarLog

logger = logging.getLogger(__name__)


def lr_at(step: int, opts: TrainConfig) -> float:
    """Linear warm-up, then cosine decay to 1% of the peak."""
    if step < opts.warmup_steps:
        return opts.lr * (step + 1) / opts.warmup_steps
    progress = (step - opts.warmup_steps) / max(1, opts.steps - opts.warmup_steps)
    return opts.lr * (0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * min(1.0, progress))))


def supervised_loss(
    model: ViTaPEs,
    v: torch.Tensor,
    t: torch.Tensor,
    y: dict[str, torch.Tensor],
    teacher: Teacher | None = None,
    forward: nn.Module | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The heads' weighted cross-entropy (with a teacher, blended with its soft labels); `forward`
    is the model as called (DistributedDataParallel's wrapper under torchrun)."""
    out = (forward or model)(v, t)
    losses = {name: F.cross_entropy(out[name].float(), y[name]) for name in model.heads}
    total = sum(loss_weight(n) * loss for n, loss in losses.items())
    if teacher is not None:
        taught = teacher.logits(v, t)
        soft = distillation_loss(out, taught, model.heads, teacher.temperature)
        total = (1 - teacher.weight) * total + teacher.weight * soft
        if teacher.embedding_weight:
            total = total + teacher.embedding_weight * embedding_loss(out["embedding"], taught["embedding"])
    first = next(iter(model.heads))  # the primary head: category by default, grasp for grasps
    acc = (out[first].argmax(-1) == y[first]).float().mean().item()
    assert isinstance(total, torch.Tensor)
    per_head = {f"loss_{name}": loss.item() for name, loss in losses.items()}
    return total, {"loss": total.item(), "acc": acc, **per_head}


def resolve_tied_geometry(opts: TrainConfig) -> TrainConfig:
    """`tied_geometry` None -> whether the data's synth.json says located touch."""
    if opts.tied_geometry is not None:
        return opts
    tied = data_is_located(opts.data)
    if tied:
        logger.info("located-touch data (synth.json): one crop, flip and rotation per pair for both streams")
    return opts.with_(tied_geometry=tied)


class TrainingRun:
    """One run of `train`, in the shape of torchtune's recipes: `__init__` joins the processes and
    refuses what cannot run, `setup` builds the data, model, optimiser and teacher and resumes,
    `step` is one optimiser step, `save` writes a checkpoint, `train` is the loop, `cleanup` closes.

    Under torchrun every process runs the same code on its rows of each global batch; only rank 0
    writes checkpoints, logs and scalars (training/distributed.py)."""

    def __init__(self, cfg: ViTaPEsConfig, opts: TrainConfig) -> None:
        self.ranks, self.device = distributed.start(opts.device, opts.batch_size)
        torch.set_num_threads(opts.threads)
        torch.manual_seed(opts.seed)  # the same initial weights in every process
        self.cfg, self.opts = cfg, opts.with_(bf16=opts.uses_bf16())  # the config says what ran

    def setup(self) -> None:
        from model_export import mae

        opts, rows = self.opts, self.ranks.rows(self.opts.batch_size)
        specs = specs_for(self.cfg)
        data = load_set(opts.data, "train", specs[0].size, opts.tactile_sensors)
        reference: dict[str, str] = {}
        if opts.tactile_reference is not None:
            specs, reference = with_tactile_reference(specs, data, opts, write=self.ranks.main)
        self.cfg = cfg = fit_to_data(self.cfg, data)
        self.opts = opts = resolve_tied_geometry(opts)
        self.tactile_spec, self.specs = specs[1], specs
        self.eval_set = (
            load_set(opts.eval_data, "test", specs[0].size, opts.tactile_sensors) if opts.eval_data else None
        )
        self.batches = PairBatches(
            data.visual_or_blank(), data.tactile, data.labels, specs, opts.batch_size, opts.seed, rows=rows
        )
        self.twin_batches = twin_pairs(data, specs, opts, rows) if opts.twins_first > 0 else None
        self.model = self.build_model(mae.MaskedAutoencoder(cfg, **opts.extra) if opts.mode == "mae" else None)
        self.teacher = load_teacher(opts.teacher, specs[1], opts, self.device) if opts.teacher is not None else None
        self.params = trainable_parameters(self.model, opts.mode)
        self.optimizer = torch.optim.AdamW(self.params, lr=opts.lr, weight_decay=opts.weight_decay, betas=(0.9, 0.95))
        self.meta = {
            "config": cfg.to_dict(),
            "mode": opts.mode,
            "data": str(opts.data),
            "labels": {head: data.label_names[head] for head, _ in cfg.heads},
            "inputs": {"visual": specs[0].describe(), "tactile": {**specs[1].describe(), **reference}},
            "options": opts.model_dump(mode="json"),
            "provenance": provenance(opts),  # the config as resolved: what config.yaml says too
        }
        if opts.sensor_aug > 0 and data.tactile.shape[-1] != 3:
            raise ValueError("--sensor-aug needs one 3-channel tactile frame per pair")
        self.background = None
        if opts.sensor_aug > 0 and opts.tactile_reference is None:
            self.background = background_estimate(data.tactile, specs[1], seed=opts.seed).to(self.device)
        self.start_step, self.elapsed_before = resume(opts.out / "last", self.model, self.optimizer)
        self.gen = torch.Generator().manual_seed(opts.seed + self.start_step)
        self.forward = distributed.wrap(self.model, self.ranks, self.device)
        if self.ranks.main:
            write_config(opts, opts.out / "config.yaml")
            self.scalars = ScalarLog(opts.log_dir or opts.out / "tensorboard", self.start_step)

    def build_model(self, mae_model: nn.Module | None) -> nn.Module:
        module: nn.Module
        if mae_model is not None:
            module = mae_model
        else:
            module = ViTaPEs(self.cfg)
            if self.opts.init is not None:
                encoder = load_checkpoint(self.opts.init)[0]
                transfer_encoder(module, encoder, heads=self.opts.init_heads, blocks=self.opts.init_blocks)
            module.set_tactile_normalisation(self.tactile_spec.mean, self.tactile_spec.std)  # pruning's energy
        return module.to(self.device)

    def step(self, step: int) -> dict[str, float]:
        """One optimiser step on the global batch `step` (this process's rows of it)."""
        opts, device = self.opts, self.device
        for group in self.optimizer.param_groups:
            group["lr"] = lr_at(step, opts)
        twins = self.twin_batches is not None and step < opts.twins_first
        v, t, y = (self.twin_batches if twins else self.batches).next()  # type: ignore[union-attr]
        v, t, y = v.to(device), t.to(device), {k: a.to(device) for k, a in y.items()}
        draws = Draws(self.gen, opts.batch_size, self.ranks.rows(opts.batch_size))
        v, t = augment_pair(v, t, self.background, self.tactile_spec, draws, opts)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=opts.bf16):
            if opts.mode == "mae":
                loss = self.forward(v, t)
                stats = {"loss": loss.item()}
            else:
                loss, stats = supervised_loss(self.model, v, t, y, self.teacher, self.forward)  # type: ignore[arg-type]
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        stats["grad_norm"] = float(nn.utils.clip_grad_norm_(self.params, 1.0))
        self.optimizer.step()
        return stats

    def save(self, path: Path, step: int, elapsed: float, with_optimizer: bool = True) -> None:
        if self.ranks.main:
            meta = {**self.meta, "step": step, "elapsed_s": elapsed, "loss": self.last_loss}
            if self.eval_set is not None and path.name == "last":  # the final save is the same weights
                meta["eval"] = top1_by_head(self.model, self.eval_set, self.specs, self.device)
                self.scalars.write(step, meta["eval"], group="eval")
                logger.info("step %d eval %s", step, " ".join(f"{k} {v:.3f}" for k, v in meta["eval"].items()))
            save_checkpoint(path, self.model, meta, self.optimizer if with_optimizer else None)

    def train(self) -> Path:
        """Run (or resume) the loop; returns the path of the final checkpoint (without suffix)."""
        from tqdm import tqdm

        opts = self.opts
        self.model.train()
        t0 = time.perf_counter()
        steps = range(self.start_step, opts.steps)
        show = opts.progress and self.ranks.main
        bar = tqdm(steps, initial=self.start_step, total=opts.steps, desc=opts.mode, unit="step", disable=not show)
        done, elapsed = self.start_step, self.elapsed_before
        self.last_loss: float | None = None  # the last step's, recorded in the checkpoints
        for step in bar:
            stats = self.step(step)
            self.last_loss = round(stats["loss"], 6)
            done, elapsed = step + 1, self.elapsed_before + time.perf_counter() - t0
            rate = (done - self.start_step) / (time.perf_counter() - t0)
            bar.set_postfix(loss=f"{stats['loss']:.3f}", acc=f"{stats.get('acc', 0):.2f}", steps_s=f"{rate:.2f}")
            self.report(done, stats, rate, elapsed)
            out_of_time = opts.max_minutes > 0 and elapsed > opts.max_minutes * 60
            if done % opts.save_every == 0 or done == opts.steps or out_of_time:
                self.save(opts.out / "last", done, elapsed)
            if out_of_time:
                logger.warning("wall-clock budget of %.0f min reached at step %d", opts.max_minutes, done)
                break
        final = opts.out / "final"
        self.save(final, done, self.elapsed_before + time.perf_counter() - t0, with_optimizer=False)
        return final

    def report(self, step: int, stats: dict[str, float], steps_per_s: float, elapsed: float) -> None:
        lr = lr_at(step - 1, self.opts)
        if self.ranks.main:
            self.scalars.write(step, {**stats, "lr": lr, "steps_per_s": steps_per_s})
        if step % 20 == 0:
            logger.info(
                "step %d loss %.4f acc %.3f lr %.2e elapsed %.0fs",
                step,
                stats["loss"],
                stats.get("acc", 0.0),
                lr,
                elapsed,
            )

    def cleanup(self) -> None:
        if self.ranks.main and hasattr(self, "scalars"):
            self.scalars.close()
        distributed.stop(self.ranks)


def train(cfg: ViTaPEsConfig, opts: TrainConfig) -> Path:
    """Run (or resume) training; returns the path of the final checkpoint (without suffix)."""
    run = TrainingRun(cfg, opts)
    try:
        run.setup()
        return run.train()
    finally:
        run.cleanup()


def fit_to_data(cfg: ViTaPEsConfig, data: PairSet) -> ViTaPEsConfig:
    """The heads and tactile channels the data calls for (grasps: one `grasp` head, 6 channels).

    Touch-and-Go data keeps the configured heads (category, hardness, texture by default)."""
    heads = tuple((head, len(data.label_names[head])) for head in data.labels)
    if {h for h, _ in cfg.heads} == set(data.labels):
        heads = cfg.heads
    return dataclasses.replace(cfg, heads=heads, tactile_channels=data.tactile_channels)


def trainable_parameters(module: nn.Module, mode: str) -> list[nn.Parameter]:
    """Linear probe: only the heads learn; the encoder is frozen."""
    if mode == "linear_probe":
        assert isinstance(module, ViTaPEs)
        for name, p in module.named_parameters():
            p.requires_grad = name.startswith("heads.")
    return [p for p in module.parameters() if p.requires_grad]
