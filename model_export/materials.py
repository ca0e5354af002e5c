"""The 20 synthetic material categories, named after Touch-and-Go's, and how each looks and feels.

Each category has a *look* (visual appearance) and a *feel* (tactile surface and compliance).
Some categories share a look but feel different (plastic/rubber, the two fabrics, concrete/rock,
soil/sand, grass/plants, wood/tree) and some share a feel but look different (glass/metal,
brick/gravel, tile/plastic, leather/paper): neither modality alone can separate all 20.
Hardness and texture labels follow from the feel, as Touch-and-Go derives hardness from material.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Look:
    pattern: str  # a pattern_field() kind: speckle, glossy, grain, brushed, bricks, tiles, weave, ...
    rgb: tuple[float, float, float]  # mean albedo on [0, 1]; a negative hue jitter means "any hue"
    hue_jitter: float  # per-instance colour jitter (0.5 = any colour)
    period_px: float  # pattern scale at the nominal camera distance
    contrast: float  # albedo modulation by the pattern
    relief: float  # strength of height-derived shading


@dataclass(frozen=True)
class Feel:
    pattern: str  # flat | orange | grain | bumps | weave | ridges | bark | cells | hatch
    period_mm: float
    amp_mm: float  # peak-to-mean relief of the surface
    hard: bool


LOOKS = {
    "grey_speckle": Look("speckle", (0.55, 0.55, 0.53), 0.03, 6.0, 0.35, 0.5),
    "plastic": Look("glossy", (0.80, 0.15, 0.15), 0.5, 40.0, 0.10, 0.1),
    "glass": Look("glossy", (0.70, 0.82, 0.85), 0.04, 60.0, 0.05, 0.05),
    "wood": Look("grain", (0.55, 0.36, 0.20), 0.05, 10.0, 0.35, 0.3),
    "metal": Look("brushed", (0.62, 0.63, 0.66), 0.02, 3.0, 0.20, 0.1),
    "brick": Look("bricks", (0.62, 0.27, 0.18), 0.05, 48.0, 0.45, 0.6),
    "tile": Look("tiles", (0.90, 0.89, 0.84), 0.05, 64.0, 0.50, 0.3),
    "leather": Look("blotch", (0.35, 0.20, 0.12), 0.05, 8.0, 0.25, 0.4),
    "fabric": Look("weave", (0.25, 0.35, 0.65), 0.5, 5.0, 0.35, 0.5),
    "paper": Look("fibre", (0.93, 0.92, 0.88), 0.02, 4.0, 0.08, 0.1),
    "soil": Look("speckle", (0.45, 0.33, 0.22), 0.04, 4.0, 0.30, 0.6),
    "green": Look("blades", (0.25, 0.50, 0.18), 0.06, 6.0, 0.40, 0.6),
    "gravel": Look("pebbles", (0.50, 0.48, 0.45), 0.05, 18.0, 0.55, 0.8),
    "other": Look("checker", (0.55, 0.30, 0.60), 0.5, 20.0, 0.40, 0.2),
}

FEELS = {
    "flat": Feel("flat", 1.0, 0.0, True),
    "orange": Feel("orange", 1.2, 0.015, True),
    "fine_grain": Feel("grain", 0.45, 0.05, True),
    "bumps": Feel("bumps", 2.6, 0.25, True),
    "coarse_grain": Feel("grain", 1.2, 0.14, True),
    "rubber": Feel("grain", 0.8, 0.03, False),
    "weave_fine": Feel("weave", 0.7, 0.06, False),
    "weave_coarse": Feel("weave", 1.8, 0.10, False),
    "soil": Feel("orange", 2.2, 0.04, False),
    "sand": Feel("grain", 0.3, 0.07, False),
    "grass": Feel("ridges", 1.3, 0.15, False),
    "leaf": Feel("ridges", 3.5, 0.03, False),
    "wood": Feel("ridges", 0.6, 0.02, True),
    "bark": Feel("bark", 2.2, 0.30, True),
    "cells": Feel("cells", 0.9, 0.04, False),
    "hatch": Feel("hatch", 1.2, 0.08, True),
}

# (name, look, feel); the index is the material id, as in Touch-and-Go's category_reference.txt.
CATEGORIES: tuple[tuple[str, str, str], ...] = (
    ("Concrete", "grey_speckle", "fine_grain"),
    ("Plastic", "plastic", "orange"),
    ("Glass", "glass", "flat"),
    ("Wood", "wood", "wood"),
    ("Metal", "metal", "flat"),
    ("Brick", "brick", "coarse_grain"),
    ("Tile", "tile", "orange"),
    ("Leather", "leather", "cells"),
    ("Synthetic Fabric", "fabric", "weave_fine"),
    ("Rubber", "plastic", "rubber"),
    ("Paper", "paper", "cells"),
    ("Tree", "wood", "bark"),
    ("Grass", "green", "grass"),
    ("Soil", "soil", "soil"),
    ("Rock", "grey_speckle", "bumps"),
    ("Gravel", "gravel", "coarse_grain"),
    ("Sand", "soil", "sand"),
    ("Plants", "green", "leaf"),
    ("Natural Fabric", "fabric", "weave_coarse"),
    ("Other", "other", "hatch"),
)

CATEGORY_NAMES = tuple(name for name, _, _ in CATEGORIES)
# The categories whose feel another category shares: touch alone cannot tell them apart (on
# `synth --located-touch` data only where the contact sits can).
TWIN_FEEL_IDS = tuple(i for i, (_, _, feel) in enumerate(CATEGORIES) if sum(c[2] == feel for c in CATEGORIES) > 1)
SMOOTH_FEELS = {"flat", "orange", "rubber", "soil", "leaf", "wood", "cells"}


def hardness_of(material_id: int) -> int:
    """0 = hard, 1 = soft: derived from the material, as in Touch-and-Go."""
    return 0 if FEELS[CATEGORIES[material_id][2]].hard else 1


def texture_of(material_id: int) -> int:
    """0 = smooth, 1 = rough."""
    return 0 if CATEGORIES[material_id][2] in SMOOTH_FEELS else 1
