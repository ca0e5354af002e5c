"""The training verbs: `train` (one run, on one process or under torchrun) and `ablate` (the
paper's ablation arms, each trained, exported and evaluated)."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from model_export.ablate import Recipe
from model_export.cli.typed import PROG, Verb
from model_export.ship import ShipConfig
from model_export.training.options import TrainConfig


def require_paths(cfg: TrainConfig) -> None:
    """Refuse a named input that is not there before any data is read or a model built: minutes
    later, it would end in a traceback."""
    for option in ("data", "init", "tactile_reference", "teacher"):
        value = getattr(cfg, option)
        if value is not None and not Path(value).exists():
            raise SystemExit(f"--{option.replace('_', '-')} {value}: no such file or folder")


def train(cfg: TrainConfig) -> int:
    from model_export.training.loop import train as run

    require_paths(cfg)
    final = run(cfg.architecture(), cfg)
    if os.environ.get("RANK", "0") == "0":  # under torchrun, one process answers
        print(json.dumps({"checkpoint": str(final.with_suffix(".safetensors"))}))
    return 0


def ablate(recipe: Recipe) -> int:
    from model_export.ablate import ablate as run
    from model_export.ablate import curves_table, init_energy

    if recipe.init_energy:
        print(init_energy(recipe))
    elif recipe.curves:
        print(curves_table(Path(recipe.out)))
    else:
        print(run(recipe, only=recipe.only or None).read_text())
    return 0


def ship(cfg: ShipConfig) -> int:
    from model_export.ship import CheckFailed
    from model_export.ship import ship as run

    require_paths(cfg)
    for option in ("eval_data", "cross_data", "references_data"):
        if (value := getattr(cfg, option)) is not None and not value.exists():
            raise SystemExit(f"--{option.replace('_', '-')} {value}: no such file or folder")
    try:
        summary = run(cfg)
    except CheckFailed as exc:  # no bundle was written: say which check, by how much
        sys.stderr.write(f"{PROG} ship: no bundle at {cfg.out}: {exc}\n")
        return 1
    print(json.dumps(summary, indent=2))
    return 0


VERBS = (
    Verb(
        "train",
        "train ViTaPEs (supervised, MAE pretraining, or linear probe); torchrun runs it on N processes",
        TrainConfig,
        train,
    ),
    Verb(
        "ship",
        "from data to a gated bundle: train (resuming), export, quantize, gate, evaluate, and the model card",
        ShipConfig,
        ship,
    ),
    Verb("ablate", "train, export and evaluate the paper's PE and stem ablation arms", Recipe, ablate),
)
