"""The paper's positional-encoding and stem ablations, run with the project's own commands.

Every arm is trained on the same data with the same recipe, budget and seed schedule, exported and
evaluated exactly as a shipped model is (`python -m model_export train / export / evaluate`, each a
subprocess, so the table's numbers come from the commands it prints). Resumable: a finished arm
(its eval.json exists) is skipped, an interrupted one resumes from its last checkpoint. The table
(mean and spread over seeds) is rewritten after every arm, so an unfinished run still reports.
"""

from __future__ import annotations

import json
import logging
import re
import shlex
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, model_validator

from model_export.cli.bundle_verbs import EvaluateConfig, ExportConfig
from model_export.cli.typed import command
from model_export.heads import TAG_HEADS
from model_export.training.options import TrainConfig

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Arm:
    name: str
    overrides: dict[str, Any]  # the TrainConfig fields that make this arm (the rest of the recipe is shared)
    paper: str  # what the paper reports for it (TAG category top-1, supervised)


ARMS = (
    Arm("both learned (reference)", {"local_pe": "learned", "global_pe": "learned"}, "80.1"),
    Arm("only global", {"local_pe": "none", "global_pe": "learned"}, "76.9"),
    Arm("only local", {"local_pe": "learned", "global_pe": "none"}, "77.2"),
    Arm("neither", {"local_pe": "none", "global_pe": "none"}, "-"),
    Arm("sinusoidal local and global", {"local_pe": "sinusoidal", "global_pe": "sinusoidal"}, "76.2-76.5"),
    Arm("PE after g", {"stem": "pe_after"}, "3-5 below"),
    Arm("linear g", {"stem": "linear"}, "3-5 below"),
    Arm("no g", {"stem": "none"}, "3-5 below"),
    # Not one of the paper's arms: the sinusoidal arm at the learned tables' initial scale, to tell
    # a PE's kind from its amplitude (models/ABLATIONS.md).
    Arm(
        "sinusoidal scaled (x0.028)",
        {"local_pe": "sinusoidal", "global_pe": "sinusoidal", "sinusoid_scale": 0.028},
        "-",
    ),
)

COLUMNS = (  # (header, key in evaluate's report): every head of the material model (model_export/heads.py)
    ("category", "category_top1"),
    # On located-touch data only where the contact sits tells a twin-feel category (evaluate.top1_by_feel).
    ("category, the 8 twin-feel categories", "twins"),
    ("category, the 12 others", "others"),
    *((head.name, f"{head.name}_top1") for head in TAG_HEADS[1:]),
    ("zero-shot same sensor", "zero_shot_top1_same_sensor"),
    ("zero-shot cross sensor", "zero_shot_top1_cross_sensor"),
    ("category, 40% tactile masked", "mask_0.4"),
    ("category, 100% tactile masked", "mask_1.0"),
)


class Recipe(BaseModel):
    """The `ablate` verb: every arm trained, exported and evaluated with one recipe."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    data: str = Field("data/train", description="training data")
    eval_data: str = Field("data/eval_gelsight", description="the evaluation set")
    cross_data: str = Field("data/eval_mini", description="the same contacts through another sensor")
    out: str = Field("runs/ablate", description="one folder per arm and seed, and table.md")
    # D128 L3: 1800 steps fit a 2-core CPU, and touch is learned (models/ABLATIONS.md)
    preset: str = "compact"
    img_size: int = 96
    steps: int = Field(1800, ge=1)
    batch_size: int = Field(32, ge=1)
    lr: float = Field(5e-4, gt=0)
    warmup_steps: int = Field(100, ge=0)
    twins_first: int = Field(0, ge=0, description="train's twins_first, every arm (a curriculum for located data)")
    # A two-stage curriculum for located data: first this many steps on `first_stage_data` (e.g.
    # `synth --located-layout halves-left`, where vision with a position code learns the label
    # alone), without augmentation, whose flip would undo that data's fixed side; then the recipe
    # above from those weights (heads included). "" and 0: none.
    first_stage_data: str = Field("", description="a two-stage curriculum: every arm first trains on this data")
    first_stage_steps: int = Field(0, ge=0, description="the first stage's steps, without augmentation")
    threads: int = Field(2, ge=1, description="train's threads (1: two ablate processes side by side)")
    seeds: tuple[int, ...] = (0, 1)
    only: list[str] = Field(default_factory=list, description="arm slugs to run (others are reported if done)")
    init_energy: bool = Field(
        False, description="train nothing: each arm's joint-sequence RMS and input-dependent energy at initialisation"
    )
    curves: bool = Field(
        False, description="train nothing: a row per run under out, its training-batch accuracy per stage and top-1"
    )

    @model_validator(mode="after")
    def _stages_together(self) -> Recipe:
        if bool(self.first_stage_data) != (self.first_stage_steps > 0):
            raise ValueError("ablate: --first-stage-data and --first-stage-steps go together")
        return self

    def slug(self, arm: Arm) -> str:
        return arm.name.split(" (")[0].replace(" ", "-").replace("and-", "")

    def run_dir(self, arm: Arm, seed: int) -> Path:
        return Path(self.out) / f"{self.slug(arm)}-s{seed}"

    def plan(self, arm: Arm, seed: int) -> list[tuple[str, BaseModel]]:
        """The verbs that make one (arm, seed), in order, each with its config."""
        run = self.run_dir(arm, seed)
        shared: dict[str, Any] = {
            "preset": self.preset,
            "img_size": self.img_size,
            **arm.overrides,
            "batch_size": self.batch_size,
            "lr": self.lr,
            "warmup_steps": self.warmup_steps,
            "seed": seed,
            "threads": self.threads,
        }
        first_stage = []
        if self.first_stage_steps:
            stage1 = TrainConfig(
                data=self.first_stage_data, out=run / "stage1", steps=self.first_stage_steps, augment=0, **shared
            )
            first_stage = [("train", stage1)]
            shared.update(init=run / "stage1" / "final.safetensors", init_heads=True)
        return [
            *first_stage,
            ("train", TrainConfig(data=self.data, out=run, steps=self.steps, twins_first=self.twins_first, **shared)),
            (
                "export",
                ExportConfig(
                    checkpoint=run / "final.safetensors", out=run / "bundle", name=f"ablation-{self.slug(arm)}-s{seed}"
                ),
            ),
            (
                "evaluate",
                EvaluateConfig(
                    bundle=run / "bundle",
                    data=self.eval_data,
                    cross_data=self.cross_data,
                    json=run / "eval.json",
                    mask_fractions=(0.0, 0.4, 1.0),
                ),
            ),
        ]

    def commands(self, arm: Arm, seed: int) -> list[list[str]]:
        """The plan's command lines, each config written beside the run (`<step>-<verb>.yaml`)."""
        run = self.run_dir(arm, seed)
        return [command(verb, cfg, run / f"{i}-{verb}.yaml") for i, (verb, cfg) in enumerate(self.plan(arm, seed))]


def run_arm(recipe: Recipe, arm: Arm, seed: int) -> dict[str, Any] | None:
    """Train, export and evaluate one (arm, seed) unless done; returns its report (None on failure)."""
    run = recipe.run_dir(arm, seed)
    report_path = run / "eval.json"
    if not report_path.exists():
        run.mkdir(parents=True, exist_ok=True)
        start = time.perf_counter()
        for cmd in recipe.commands(arm, seed):
            logger.info("$ %s", shlex.join(cmd))
            with (run / "log.txt").open("a") as log:
                if subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, check=False).returncode:
                    logger.error("%s seed %d failed; see %s", arm.name, seed, run / "log.txt")
                    return None
        (run / "wall.json").write_text(json.dumps({"seconds": time.perf_counter() - start}))
    report: dict[str, Any] = json.loads(report_path.read_text())
    return report


def row_values(report: dict[str, Any]) -> dict[str, float]:
    masked = report["tactile_masking_category_top1"]
    values = {k: float(report[k]) for _, k in COLUMNS if k in report}
    values["mask_0.4"], values["mask_1.0"] = float(masked["0.4"]), float(masked["1.0"])
    values.update({k: float(v) for k, v in report.get("category_top1_by_feel", {}).items()})
    return values


def table(recipe: Recipe, results: dict[tuple[str, int], dict[str, float]]) -> str:
    """Markdown: mean (and min-max over seeds) per column, in %, plus the paper's figure."""
    head = "| arm | seeds done | " + " | ".join(h for h, _ in COLUMNS) + " | paper (TAG category) |"
    lines = [head, "|" + "---|" * (len(COLUMNS) + 3)]
    for arm in ARMS:
        runs = [results[(arm.name, s)] for s in recipe.seeds if (arm.name, s) in results]
        cells = []
        for _, key in COLUMNS:
            vals = [100 * r[key] for r in runs if key in r]
            if not runs:
                cells.append("not run")
            elif not vals:
                cells.append("-")  # a report from before this column
            elif len(vals) == 1:
                cells.append(f"{vals[0]:.1f}")
            else:
                cells.append(f"{sum(vals) / len(vals):.1f} ({min(vals):.1f}-{max(vals):.1f})")
        lines.append(f"| {arm.name} | {len(runs)}/{len(recipe.seeds)} | " + " | ".join(cells) + f" | {arm.paper} |")
    return "\n".join(lines) + "\n"


def arm_config(arm: Arm) -> dict[str, Any]:
    """The arm's ViTaPEsConfig overrides."""
    return dict(arm.overrides)


def init_energy(recipe: Recipe, batch: int = 16, seed: int = 0) -> str:
    """Markdown: per arm, at initialisation, the RMS of the joint sequence that enters the encoder
    (after g and the PEs) and the share of its energy that depends on the input (its variance over
    a batch of random normalised images, over its mean square). No training: a few seconds."""
    import torch

    from model_export.config import preset
    from model_export.model import ViTaPEs

    torch.manual_seed(seed)
    size = recipe.img_size
    visual, tactile = torch.randn(batch, 3, size, size), torch.randn(batch, 3, size, size)
    lines = ["| arm | token RMS | input-dependent share of energy |", "|---|---|---|"]
    for arm in ARMS:
        model = ViTaPEs(preset(recipe.preset, img_size=size, **arm_config(arm))).eval()
        with torch.no_grad():
            x = model.fuse(model.embed_visual(visual), model.embed_tactile(tactile))
        energy = float(x.pow(2).mean())
        lines.append(f"| {arm.name} | {energy**0.5:.3f} | {float(x.var(0).mean()) / energy:.3f} |")
    return "\n".join(lines) + "\n"


def training_curves(log_text: str, window: int = 10, reach: float = 0.9) -> list[tuple[int, float, int | None]]:
    """Per training in an arm's log.txt (a curriculum's stage 1 and 2): (steps, mean training-batch
    accuracy over its last `window` logged steps, the first logged step whose trailing `window`-mean
    reaches `reach`, None if none). `train` logs one batch's accuracy every 20 steps."""
    runs: list[list[tuple[int, float]]] = []
    for step, acc in re.findall(r"(?:train|loop): step (\d+) loss \S+ acc (\S+)", log_text):
        if not runs or int(step) <= runs[-1][-1][0]:  # the step count restarts: the next training
            runs.append([])
        runs[-1].append((int(step), float(acc)))
    curves = []
    for points in runs:
        means = [
            sum(a for _, a in points[max(0, i + 1 - window) : i + 1]) / min(window, i + 1) for i in range(len(points))
        ]
        first = next((points[i][0] for i in range(window - 1, len(points)) if means[i] >= reach), None)
        curves.append((points[-1][0], means[-1], first))
    return curves


def curves_table(out: Path) -> str:
    """Markdown, a row per run under `out` (`ablate --curves`): its training-batch accuracy per
    training (a curriculum's first stage, then the recipe's) and, once evaluated, its test category
    top-1 on the twin-feel categories (all categories where the data has no twin split), with and
    without touch."""
    lines = [
        "| run | first stage: training batches, last 200 steps | training: first step at 90% (200-step mean) "
        "| training: batches, last 200 steps | test category (twins) | the same, 100% tactile masked |",
        "|---|---|---|---|---|---|",
    ]
    for log in sorted(out.glob("*/log.txt")):
        curves = training_curves(log.read_text(errors="replace"))
        if not curves:
            continue
        first_stage = f"{100 * curves[0][1]:.1f}" if len(curves) > 1 else "-"
        steps, last, first = curves[-1]
        test = ["not evaluated"] * 2
        if (log.parent / "eval.json").exists():
            report = json.loads((log.parent / "eval.json").read_text())
            top1 = report.get("category_top1_by_feel", {}).get("twins", report["category_top1"])
            masked = report["tactile_masking_category_top1"]["1.0"]  # all categories; twins-only data: the twins
            test = [f"{100 * top1:.1f}", f"{100 * masked:.1f}"]
        lines.append(
            f"| {log.parent.name} | {first_stage} | {first or 'never'} (of {steps}) | {100 * last:.1f} | "
            + " | ".join(test)
            + " |"
        )
    return "\n".join(lines) + "\n"


def ablate(recipe: Recipe, only: list[str] | None = None) -> Path:
    """Run every (arm, seed) in seed-major order (one seed of every arm first), rewriting
    `<out>/table.md` after each; returns its path."""
    out = Path(recipe.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "recipe.json").write_text(recipe.model_dump_json(indent=2))
    results: dict[tuple[str, int], dict[str, float]] = {}
    for seed in recipe.seeds:
        for arm in ARMS:
            done = out / f"{recipe.slug(arm)}-s{seed}" / "eval.json"
            if only and recipe.slug(arm) not in only and not done.exists():
                continue
            report = run_arm(recipe, arm, seed)
            if report is not None:
                results[(arm.name, seed)] = row_values(report)
            (out / "table.md").write_text(table(recipe, results))
    return out / "table.md"
