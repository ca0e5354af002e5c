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
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Arm:
    name: str
    flags: tuple[str, ...]  # train flags that make this arm (the rest of the recipe is shared)
    paper: str  # what the paper reports for it (TAG category top-1, supervised)


ARMS = (
    Arm("both learned (reference)", ("--local-pe", "learned", "--global-pe", "learned"), "80.1"),
    Arm("only global", ("--local-pe", "none", "--global-pe", "learned"), "76.9"),
    Arm("only local", ("--local-pe", "learned", "--global-pe", "none"), "77.2"),
    Arm("neither", ("--local-pe", "none", "--global-pe", "none"), "-"),
    Arm("sinusoidal local and global", ("--local-pe", "sinusoidal", "--global-pe", "sinusoidal"), "76.2-76.5"),
    Arm("PE after g", ("--stem", "pe_after"), "3-5 below"),
    Arm("linear g", ("--stem", "linear"), "3-5 below"),
    Arm("no g", ("--stem", "none"), "3-5 below"),
    # Not one of the paper's arms: the sinusoidal arm at the learned tables' initial scale, to tell
    # a PE's kind from its amplitude (models/ABLATIONS.md).
    Arm(
        "sinusoidal scaled (x0.028)",
        ("--local-pe", "sinusoidal", "--global-pe", "sinusoidal", "--sinusoid-scale", "0.028"),
        "-",
    ),
)

COLUMNS = (  # (header, key in evaluate's report)
    ("category", "category_top1"),
    # On located-touch data only where the contact sits tells a twin-feel category (evaluate.top1_by_feel).
    ("category, the 8 twin-feel categories", "twins"),
    ("category, the 12 others", "others"),
    ("hardness", "hardness_top1"),
    ("texture", "texture_top1"),
    ("zero-shot same sensor", "zero_shot_top1_same_sensor"),
    ("zero-shot cross sensor", "zero_shot_top1_cross_sensor"),
    ("category, 40% tactile masked", "mask_0.4"),
    ("category, 100% tactile masked", "mask_1.0"),
)


@dataclass(frozen=True)
class Recipe:
    data: str
    eval_data: str
    cross_data: str
    out: str
    preset: str = "compact"  # D128 L3: 1800 steps fit a 2-core CPU, and touch is learned (models/ABLATIONS.md)
    img_size: int = 96
    steps: int = 1800
    batch_size: int = 32
    lr: float = 5e-4
    warmup_steps: int = 100
    twins_first: int = 0  # train --twins-first (a curriculum for located data); 0: none
    # A two-stage curriculum for located data: first this many steps on `first_stage_data` (e.g.
    # `synth --located-layout halves-left`, where vision with a position code learns the label
    # alone), without augmentation, whose flip would undo that data's fixed side; then the recipe
    # above from those weights (heads included). "" and 0: none.
    first_stage_data: str = ""
    first_stage_steps: int = 0
    threads: int = 2  # train --threads: 1 lets two ablate processes share a 2-core machine
    seeds: tuple[int, ...] = (0, 1)

    def slug(self, arm: Arm) -> str:
        return arm.name.split(" (")[0].replace(" ", "-").replace("and-", "")

    def commands(self, arm: Arm, seed: int) -> list[list[str]]:
        run = Path(self.out) / f"{self.slug(arm)}-s{seed}"
        py = [sys.executable, "-m", "model_export"]
        shared = [
            "--preset",
            self.preset,
            "--img-size",
            str(self.img_size),
            *arm.flags,
            "--batch-size",
            str(self.batch_size),
            "--lr",
            str(self.lr),
            "--warmup-steps",
            str(self.warmup_steps),
            "--seed",
            str(seed),
            "--threads",
            str(self.threads),
        ]
        first_stage = (
            [
                [
                    *py,
                    "train",
                    "--data",
                    self.first_stage_data,
                    "--out",
                    str(run / "stage1"),
                    *shared,
                    "--steps",
                    str(self.first_stage_steps),
                    "--augment",
                    "0",
                ]
            ]
            if self.first_stage_steps
            else []
        )
        init = ("--init", str(run / "stage1" / "final.safetensors"), "--init-heads") if first_stage else ()
        return [
            *first_stage,
            [
                *py,
                "train",
                "--data",
                self.data,
                "--out",
                str(run),
                *shared,
                "--steps",
                str(self.steps),
                *init,
                *(("--twins-first", str(self.twins_first)) if self.twins_first else ()),
            ],
            [
                *py,
                "export",
                "--checkpoint",
                str(run / "final.safetensors"),
                "--out",
                str(run / "bundle"),
                "--name",
                f"ablation-{self.slug(arm)}-s{seed}",
            ],
            [
                *py,
                "evaluate",
                "--bundle",
                str(run / "bundle"),
                "--data",
                self.eval_data,
                "--cross-data",
                self.cross_data,
                "--json",
                str(run / "eval.json"),
                "--mask-fractions",
                "0,0.4,1.0",
            ],
        ]


def run_arm(recipe: Recipe, arm: Arm, seed: int) -> dict[str, Any] | None:
    """Train, export and evaluate one (arm, seed) unless done; returns its report (None on failure)."""
    run = Path(recipe.out) / f"{recipe.slug(arm)}-s{seed}"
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
    """The arm's train flags as ViTaPEsConfig overrides ("--local-pe none" -> local_pe="none")."""
    pairs = zip(arm.flags[0::2], arm.flags[1::2], strict=True)
    return {flag[2:].replace("-", "_"): float(value) if flag == "--sinusoid-scale" else value for flag, value in pairs}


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
    for step, acc in re.findall(r"train: step (\d+) loss \S+ acc (\S+)", log_text):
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
    (out / "recipe.json").write_text(json.dumps(recipe.__dict__, indent=2))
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
