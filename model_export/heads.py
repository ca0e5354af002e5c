"""The task heads, each declared once: its name, its classes and their labels, its weight in the
loss, and how the Touch-and-Go loader labels a pair for it.

Everything else derives from these declarations: the default model's heads (config.DEFAULT_HEADS),
the loaders' label tables (data/tag.py), the supervised and distillation losses (training/), the
ablation table's columns (ablate.py) and the efficiency table (bench/efficiency.py); evaluate and
the exported bundle take the heads from the model. docs/development.md, "A new head", says which
files a new one touches.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from model_export.materials import CATEGORY_NAMES, hardness_of


@dataclass(frozen=True)
class TagRow:
    """What the Touch-and-Go layout says of one pair: its category id (`<split>.txt`) and its rough
    flag (`<split>_rough.txt`)."""

    category: int
    rough: int


@dataclass(frozen=True)
class Head:
    name: str
    classes: int  # the default model's output width for it (a data set's own label count wins)
    labels: tuple[str, ...] | None  # by class index; None: the data set names them (category_reference.txt)
    loss_weight: float  # in the supervised loss and the distillation's
    tag_label: Callable[[TagRow], int] | None = None  # how the Touch-and-Go loader labels a pair


CATEGORY = Head("category", len(CATEGORY_NAMES), None, 1.0, lambda row: row.category)
# Touch-and-Go derives hardness from the material (materials.hardness_of), the generator too.
HARDNESS = Head("hardness", 2, ("hard", "soft"), 0.5, lambda row: hardness_of(row.category))
TEXTURE = Head("texture", 2, ("smooth", "rough"), 0.5, lambda row: row.rough)
# Heads whose data sets label them in their own layouts (data/calandra.py, objectfolder.py, ycb_slide.py).
GRASP = Head("grasp", 2, ("success", "failure"), 1.0)
OBJECT = Head("object", 0, None, 1.0)

TAG_HEADS = (CATEGORY, HARDNESS, TEXTURE)  # the material model's, in its outputs' order
HEADS = {head.name: head for head in (*TAG_HEADS, GRASP, OBJECT)}


def loss_weight(head: str) -> float:
    """The head's weight in the supervised (and distillation) loss; a head not declared weighs 1."""
    return HEADS[head].loss_weight if head in HEADS else 1.0


def top1_columns() -> tuple[str, ...]:
    """evaluate's report keys of the material model's heads: category_top1, hardness_top1, ..."""
    return tuple(f"{head.name}_top1" for head in TAG_HEADS)
