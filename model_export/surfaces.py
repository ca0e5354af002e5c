"""Procedural surface fields for the generators (synth.py, grasp_synth.py): band-limited noise and
the materials' albedo and height patterns (weave, grain, bricks, ...), on pixel grids."""

from __future__ import annotations

import math
from functools import cache

import cv2
import numpy as np


def smooth_noise(rng: np.random.Generator, hw: tuple[int, int], period: float) -> np.ndarray:
    """Band-limited noise, unit std, features about `period` pixels wide."""
    h, w = hw
    gh, gw = max(2, int(h / max(period, 1.0) * 2) + 2), max(2, int(w / max(period, 1.0) * 2) + 2)
    field = cv2.resize(rng.standard_normal((gh, gw)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    return (field - field.mean()) / (field.std() + 1e-6)


@cache
def pixel_grid(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """(yy, xx) float32 pixel coordinates, cached per shape (read-only)."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    yy.flags.writeable = xx.flags.writeable = False
    return yy, xx


def rotated_coords(hw: tuple[int, int], angle: float) -> tuple[np.ndarray, np.ndarray]:
    yy, xx = pixel_grid(*hw)
    c, s = math.cos(angle), math.sin(angle)
    return xx * c + yy * s, -xx * s + yy * c


def pattern_field(kind: str, rng: np.random.Generator, hw: tuple[int, int], period: float) -> np.ndarray:
    """A height-like field (about unit amplitude) of the given kind; `period` in pixels."""
    angle = rng.uniform(0, math.pi)
    u, v = rotated_coords(hw, angle)
    k = 2 * math.pi / period
    if kind in ("flat",):
        return np.zeros(hw, np.float32)
    if kind in ("orange", "grain", "speckle", "fibre", "glossy"):
        return smooth_noise(rng, hw, period)
    if kind in ("bumps", "pebbles", "blotch", "cells"):
        n = smooth_noise(rng, hw, period)
        return (np.abs(n) if kind == "cells" else np.maximum(n, 0) ** 1.5) - 0.5
    if kind in ("ridges", "blades", "brushed"):
        warp = smooth_noise(rng, hw, period * 8) * (1.5 if kind != "brushed" else 0.3)
        if kind == "brushed":
            return smooth_noise(rng, hw, period) * 0.3 + np.sin(k * v * 0.2 + warp).astype(np.float32) * 0.2
        return np.sin(k * u + warp).astype(np.float32)
    if kind == "bark":
        warp = smooth_noise(rng, hw, period * 4) * 2.5
        return (np.abs(np.sin(k * u + warp)) * 2 - 1).astype(np.float32)
    if kind == "weave":
        return (np.sin(k * u) * np.sin(k * v)).astype(np.float32) * 1.5
    if kind == "hatch":
        return (np.maximum(np.sin(k * u), np.sin(k * v))).astype(np.float32)
    if kind == "checker":
        return np.sign(np.sin(k * u) * np.sin(k * v)).astype(np.float32) * 0.5
    if kind in ("bricks", "tiles"):
        return mortar(u, v, period, staggered=kind == "bricks")
    raise ValueError(f"unknown pattern {kind!r}")


def mortar(u: np.ndarray, v: np.ndarray, period: float, staggered: bool) -> np.ndarray:
    """Raised blocks (1) separated by recessed joints (-1): bricks are 2:1 and staggered."""
    row = np.floor(v / (period * (0.5 if staggered else 1.0)))
    shift = (row % 2) * 0.5 * period if staggered else 0.0
    fu = ((u + shift) % period) / period
    fv = (v % (period * (0.5 if staggered else 1.0))) / (period * (0.5 if staggered else 1.0))
    joint = np.minimum(np.minimum(fu, 1 - fu), np.minimum(fv, 1 - fv)) < 0.06
    return np.where(joint, -1.0, 1.0).astype(np.float32)
