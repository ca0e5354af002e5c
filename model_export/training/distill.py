"""Knowledge distillation: a frozen teacher's softened heads (and embedding) join the loss."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F

from model_export.heads import loss_weight
from model_export.model import ViTaPEs
from model_export.training.checkpoints import load_checkpoint
from model_export.training.options import TrainConfig
from vitapes_bundle.preprocess import InputSpec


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


def load_teacher(path: Path, student_tactile: InputSpec, opts: TrainConfig, device: torch.device) -> Teacher:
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
        total = total + loss_weight(name) * F.kl_div(log_p, q, reduction="batchmean") * temperature**2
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
