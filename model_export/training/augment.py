"""Training's augmentations: geometry and photometry per stream, and another sensor's look.

Every random draw comes from one CPU generator, whatever the device of the batch, so a seed augments
alike on a CPU and a GPU, and a process of a distributed run draws what a single process would.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from model_export.training.options import TrainConfig
from vitapes_bundle.preprocess import InputSpec


class Draws:
    """Per-sample random draws for the rows `rows` of a global batch of `batch` samples.

    Each draw is made for every sample of the global batch from `gen` (on the CPU) and then cut to
    `rows`: a process of a distributed run that augments its shard draws exactly what one process
    augmenting the whole batch draws for those samples, so 1 and N processes train alike."""

    def __init__(self, gen: torch.Generator, batch: int, rows: slice = slice(None)) -> None:
        self.gen, self.batch, self.rows = gen, batch, rows

    def rand(self, *shape: int) -> torch.Tensor:
        """Uniform [0, 1) of shape (rows, *shape)."""
        return torch.rand(self.batch, *shape, generator=self.gen)[self.rows]


RandomSource = torch.Generator | Draws


def draws_for(source: RandomSource, batch: int) -> Draws:
    """A generator as the draws of a whole batch of `batch` samples (a Draws is used as it is)."""
    return source if isinstance(source, Draws) else Draws(source, batch)


def augment(
    x: torch.Tensor, gen: RandomSource, strength: float = 1.0, geometry: torch.Tensor | None = None
) -> torch.Tensor:
    """Random resized crop, flip, small rotation, brightness/contrast: (B, C, H, W) -> same.

    Parameters are drawn per sample; called once per stream, so the two streams get independent
    draws, unless `geometry` (`draw_geometry`'s) is given: then that warp, and only the photometric
    draws are this call's. The draws come from `gen` on the CPU, whatever the device of x, so a
    seed augments alike on either (the augmentation functions below do the same)."""
    d = draws_for(gen, x.shape[0])
    theta = geometry if geometry is not None else draw_geometry(x.shape[0], d, strength)
    grid = F.affine_grid(theta.to(x.device), list(x.shape), align_corners=False)
    x = F.grid_sample(x, grid, mode="bilinear", padding_mode="reflection", align_corners=False)
    gain = (1 + (d.rand(1, 1, 1) - 0.5) * 0.4 * strength).to(x.device)
    bias = ((d.rand(1, 1, 1) - 0.5) * 0.4 * strength).to(x.device)
    return x * gain + bias


def draw_geometry(batch: int, gen: RandomSource, strength: float = 1.0) -> torch.Tensor:
    """One affine warp per sample (B, 2, 3) in normalised coordinates, for `augment(geometry=)`."""
    u = draws_for(gen, batch).rand(6)
    scale = 1.0 - 0.3 * strength * u[:, 0]  # crop 70-100% of the side
    angle = (u[:, 1] - 0.5) * 0.5 * strength  # +-0.25 rad
    flip = torch.where(u[:, 2] < 0.5, -1.0, 1.0)
    tx, ty = (u[:, 3] - 0.5) * (1 - scale) * 2, (u[:, 4] - 0.5) * (1 - scale) * 2
    cos, sin = torch.cos(angle) * scale, torch.sin(angle) * scale
    return torch.stack([torch.stack([cos * flip, -sin, tx], 1), torch.stack([sin * flip, cos, ty], 1)], 1)


def smooth_field(
    batch: int, hw: tuple[int, int], gen: RandomSource, cells: int = 3, device: torch.device | str = "cpu"
) -> torch.Tensor:
    """Per-sample, per-channel low-frequency noise on about [-1, 1]: (batch, 3, H, W) on `device`."""
    coarse = draws_for(gen, batch).rand(3, cells, cells + 1) * 2 - 1
    return F.interpolate(coarse.to(device), size=hw, mode="bicubic", align_corners=True)


def sensor_augment(
    t: torch.Tensor, background: torch.Tensor, spec: InputSpec, gen: RandomSource, p: float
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
    d = draws_for(gen, B)
    signal = random_colour_response((t * std + mean) - bg, d)  # (B, 3, H, W)
    u = d.rand(9).to(t.device)
    bg_gain = (0.6 + 0.6 * u[:, 3:6]).reshape(B, 3, 1, 1)
    bg_shift = (-0.25 + 0.35 * u[:, 6:9]).reshape(B, 3, 1, 1)
    uneven = smooth_field(B, (H, W), d, device=t.device) * 0.15 * d.rand(1, 1, 1).to(t.device)
    new = ((bg * bg_gain + bg_shift + uneven + signal).clamp(0, 1) - mean) / std
    chosen = (d.rand(1, 1, 1) < p).to(t.device, t.dtype)
    return chosen * new + (1 - chosen) * t


def random_colour_response(
    signal: torch.Tensor, gen: RandomSource, cross_talk: float = 0.4, permute: bool = False
) -> torch.Tensor:
    """A (B, 3, H, W) colour signal through a random 3x3 response per sample: per-channel gains
    log-uniform over 0.5-3x, cross-talk between channels up to `cross_talk` of a gain (either sign),
    and with `permute` the channels in a random order (another sensor's LEDs placed otherwise)."""
    d = draws_for(gen, signal.shape[0])
    u = d.rand(3)
    gains = torch.exp(math.log(0.5) + (math.log(3.0) - math.log(0.5)) * u)  # (B, 3)
    cross = (d.rand(3, 3) - 0.5) * 2 * cross_talk * (1 - torch.eye(3))
    response = torch.diag_embed(gains) + cross * gains[:, None, :]  # (B, 3, 3)
    if permute:
        order = torch.argsort(d.rand(3), dim=1)
        response = torch.eye(3)[order] @ response
    return torch.einsum("bij,bjhw->bihw", response.to(signal.device, signal.dtype), signal)


def reference_augment(t: torch.Tensor, spec: InputSpec, gen: RandomSource, p: float) -> torch.Tensor:
    """A random other sensor's look for a fraction p of normalised difference frames (B, 3, H, W).

    With the sensor's own no-contact frame subtracted (`reference_spec`), what differs between two
    sensors is the colour response to the same indentation: a random 3x3 response with the channels
    in a random order and strong cross-talk (`random_colour_response`: the LEDs' colours and places
    differ from one sensor design to another), plus a small per-channel offset and uneven field for
    what the subtraction leaves (illumination drift, the frame's overall gain)."""
    B, _, H, W = t.shape
    mean = torch.tensor(spec.mean, dtype=t.dtype, device=t.device).reshape(1, 3, 1, 1)
    std = torch.tensor(spec.std, dtype=t.dtype, device=t.device).reshape(1, 3, 1, 1)
    d = draws_for(gen, B)
    signal = random_colour_response(t * std + mean, d, cross_talk=0.8, permute=True)
    offset = ((d.rand(3, 1, 1) - 0.5) * 0.06).to(t.device)
    uneven = smooth_field(B, (H, W), d, device=t.device) * 0.03 * d.rand(1, 1, 1).to(t.device)
    new = (signal + offset + uneven - mean) / std
    chosen = (d.rand(1, 1, 1) < p).to(t.device, t.dtype)
    return chosen * new + (1 - chosen) * t


def augment_pair(
    v: torch.Tensor,
    t: torch.Tensor,
    background: torch.Tensor | None,
    tactile: InputSpec,
    gen: RandomSource,
    opts: TrainConfig,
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
