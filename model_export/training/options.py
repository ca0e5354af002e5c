"""What a training run is: one typed config, its fields the `train` verb's flags.

`python -m model_export train` generates its command line from `TrainConfig`'s fields (model_export/
cli/typed.py), reads the same keys from `--config run.yaml`, and writes the resolved config beside
every checkpoint (training/provenance.py). A new option is one field here, with its description.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator
from pydantic_settings import CliSuppress

from model_export.config import Modalities, PEKind, StemKind, ViTaPEsConfig, preset

Mode = Literal["supervised", "mae", "linear_probe"]
# Where oneDNN runs bf16 matrix products natively; elsewhere autocast converts and loses.
BF16_FLAGS = {"avx512_bf16", "amx_bf16"}

# The architecture fields a run may override on its preset (None: the preset's own value).
ARCHITECTURE_FIELDS = (
    "img_size",
    "modalities",
    "local_pe",
    "global_pe",
    "stem",
    "sinusoid_scale",
    "tactile_keep",
    "attentive_keep",
    "attentive_from",
    "attentive_fuse",
    "merge_tokens",
)


class TrainConfig(BaseModel):
    """A training run: the data, the architecture (a preset and its overrides) and the recipe."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    data: Path = Field(
        description="data folder: Touch-and-Go, Calandra grasp (*.h5), ObjectFolder Real or YCB-Slide layout (detected)"
    )
    out: Path = Field(description="run folder: checkpoints last.* and final.*; a run there resumes")
    mode: Mode = Field("supervised", description="supervised, mae (pretraining) or linear_probe")

    # -- the architecture ----------------------------------------------------------------------
    preset: str = Field(
        "supervised", description="minimal | moderate | balanced | extended | supervised | compact | tiny"
    )
    img_size: int | None = Field(None, description="override the preset's image size")
    modalities: Modalities | None = None
    local_pe: PEKind | None = None
    global_pe: PEKind | None = None
    stem: StemKind | None = None
    sinusoid_scale: float | None = Field(None, description="multiplies the sinusoidal PE tables (default 1)")
    tactile_keep: int | None = Field(
        None,
        description="contact-aware token pruning: only the K tactile patches of most difference-frame energy "
        "go through the stem and the blocks (0: all 196)",
    )
    attentive_keep: int | None = Field(
        None,
        description="pruning in later blocks (EViT): from attentive_from on, only CLS and the K tokens CLS "
        "attends to most go on (0: none pruned)",
    )
    attentive_from: int | None = Field(None, description="the block that prunes (default 1)")
    attentive_fuse: bool = Field(
        False,
        description="with attentive_keep: EViT's fused token, the tokens not kept go on averaged into one "
        "(weighted by CLS's attention), attended to as the tokens it stands for",
    )
    merge_tokens: int | None = Field(
        None,
        description="token merging (ToMe): each block averages the R tokens most similar to a partner into it, "
        "after its attention (0: none; not with attentive_keep)",
    )

    # -- the recipe ----------------------------------------------------------------------------
    steps: int = Field(1000, ge=1, description="optimiser steps")
    batch_size: int = Field(32, ge=1, description="pairs per step (the global batch, over every process)")
    lr: float = Field(1e-4, gt=0, description="peak learning rate (AdamW, warm-up then cosine decay)")
    weight_decay: float = 0.1
    warmup_steps: int = Field(100, ge=0)
    seed: int = 0
    bf16: bool | None = Field(
        None,
        description="bf16 autocast: true, false (--no-bf16: fp32) or null: on CUDA and on a CPU with AVX512_BF16 or "
        "AMX-BF16, fp32 on other CPUs, where bf16 measured slower (models/SCALING.md)",
    )
    threads: int = Field(2, ge=1, description="torch's CPU threads per process")
    max_minutes: float = Field(0.0, ge=0, description="stop (and save) after this long; 0: no limit")
    save_every: int = Field(200, ge=1, description="steps between resumable checkpoints")
    device: str = Field(
        "cpu",
        description="where the model and the batches go: cpu, cuda or cuda:N (bf16 autocast on that device); "
        "batches are still prepared and augmented on the CPU",
    )
    progress: bool = Field(True, description="a progress bar on the terminal")
    eval_data: Path | None = Field(
        None,
        description="a data set whose test split is evaluated at each save (top-1 per head, in the log and "
        "TensorBoard); the same sensor as data",
    )
    log_dir: Path | None = Field(
        None, description="TensorBoard scalars (loss per head, lr, gradient norm, steps/s); default: out/tensorboard"
    )

    # -- starting weights ----------------------------------------------------------------------
    init: Path | None = Field(
        None,
        description="checkpoint to initialise the encoder from (linear probe, fine-tuning; a 3-channel tactile "
        "encoder is inflated to 6 channels for two sensors)",
    )
    init_heads: bool = Field(
        False, description="fine-tuning: take the heads from init too (where names and shapes match)"
    )
    init_blocks: list[int] | None = Field(
        None,
        description="which of init's transformer blocks start the model's (default: the first ones): a shallower "
        "preset from a deeper model, e.g. 0,2,4 for minimal from a 6-block model",
    )

    # -- the data and its augmentation ---------------------------------------------------------
    tactile_sensors: int = Field(
        0, ge=0, le=2, description="grasp data: 2 stacks both jaws (6 channels), 1 uses jaw A only; 0: the data's own"
    )
    augment: float = Field(
        1.0,
        ge=0,
        description="augmentation strength (crop, flip, rotation, brightness; tactile at half); 0: none, for "
        "tasks where an object's size or a contact's extent is the signal (grasps)",
    )
    sensor_aug: float = Field(
        0.0,
        ge=0,
        le=1,
        description="probability per pair of a random sensor look for the tactile frame (training/augment.py)",
    )
    # One crop, flip and rotation per pair for both streams, where a camera location and a tactile
    # location correspond (`synth --located-touch`): independent flips would mirror the contact
    # against the camera view in half the pairs.
    tied_geometry: bool | None = Field(
        None,
        description="one crop, flip and rotation per pair for both streams (yes), or independent draws (no); "
        "null (auto): yes for `synth --located-touch` data",
    )
    # A curriculum for located data: the first steps draw only the categories whose feel has a twin
    # (materials.TWIN_FEEL_IDS), where only the contact's place gives the label.
    twins_first: int = Field(
        0, ge=0, description="the first STEPS steps draw only the twin-feel categories (`synth --located-touch` data)"
    )
    tactile_reference: Path | None = Field(
        None,
        description="the training sensor's no-contact frame: tactile frames are fed as frame minus it "
        "(`no-contact-frame` writes taxim's); sensor_aug then varies the colour response only",
    )
    sensor: str = Field("", description="the name of tactile_reference's sensor (default: the data's synth.json)")

    # -- distillation --------------------------------------------------------------------------
    teacher: Path | None = Field(
        None,
        description="knowledge distillation: this checkpoint's softened head outputs join the loss "
        "(`from-onnx` makes one from a bundle)",
    )
    distill_weight: float = Field(0.5, ge=0, le=1, description="the soft labels' share of the loss")
    distill_temperature: float = Field(2.0, gt=0, description="the softmax temperature of both")
    distill_embedding_weight: float = Field(
        0.0,
        ge=0,
        description="with teacher: this weight times 1 - cosine of the student's and the teacher's embeddings joins "
        "the loss (the same width needed), for a student that answers as its teacher",
    )

    # MAE's own keyword arguments (mask ratio, decoder size); set from Python, not the command line.
    extra: CliSuppress[dict[str, Any]] = Field(default_factory=dict)

    @field_validator("mode", mode="before")
    @classmethod
    def _mode_spelling(cls, value: object) -> object:
        return value.replace("-", "_") if isinstance(value, str) else value  # the old flag's linear-probe

    @field_validator("tied_geometry", mode="before")
    @classmethod
    def _auto_is_none(cls, value: object) -> object:
        return None if value == "auto" else value  # the old flag's auto | yes | no

    def architecture(self) -> ViTaPEsConfig:
        """The preset with this run's overrides (raises config.ConfigError for a bad combination)."""
        overrides = {k: v for k in ARCHITECTURE_FIELDS if (v := getattr(self, k)) is not None}
        return preset(self.preset, **overrides)

    def uses_bf16(self) -> bool:
        """`bf16` as the run takes it: null follows the device and the CPU."""
        if self.bf16 is not None:
            return self.bf16
        return self.device.startswith("cuda") or bool(cpu_flags() & BF16_FLAGS)

    def with_(self, **changes: Any) -> TrainConfig:
        """A copy with `changes`, validated like the original."""
        return TrainConfig.model_validate({**self.model_dump(), **changes})


def cpu_flags() -> set[str]:
    """The CPU's feature flags as /proc/cpuinfo lists them (empty where there is none)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    return next((set(line.split(":", 1)[1].split()) for line in text.splitlines() if line.startswith("flags")), set())
