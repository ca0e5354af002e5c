"""Synthetic robot grasps written in the Calandra et al. (2018) layout: camera frame + two GelSight jaws.

The physics (why success needs both senses)
-------------------------------------------
A box-shaped object of one of the 20 materials (length L along the camera's x axis, height and depth
H, density rho) is grasped by a parallel-jaw gripper whose fingers close at a horizontal offset d
from its centre of mass, each pressing with normal force N. Lifting, each jaw must carry half the
weight m g by friction and both together the torque m g d of the offset. With Coulomb friction mu
and a circular contact patch of radius a (growing as N^0.6 here: steeper than Hertz's N^(1/3), so
that the patch shows the force at the model's resolution), the translational capacity
is 2 mu N and the torsional one 2 * (2/3) mu N a; a linear interaction of the two loads gives

    success  <=>  m g (1 + 1.5 d / a)  <=  2 mu N          (`holds`)

What each sense sees:
- the camera: the material's look (so mu and rho up to the instance's spread), the object's size
  (so its mass, up to rho), and where the fingers close on it (d); not how hard they squeeze.
- the GelSight jaws: the contact patch (its size and depth follow N), the material's surface
  texture (mu, roughly), and marker shear from the weight's tangential load on each jaw, which
  grows with m g / (2 mu N) and saturates at slip; not the offset d, nor the object's size.
The gripper either squeezes gently or firmly (two force settings, each with its spread) and either
closes near the centre of mass or well off it (a planner that hits or misses the centre). Objects
are heavy enough (solid, densities below) that a grasp holds mostly when it is both firm and
centred: vision alone sees the offset but not the force, touch alone sees the force (the patch)
and the shear but not the lever arm; together they decide.
`python -m model_export synth --task grasp` writes `design.json` with the share of grasps each
sense alone could call right with everything it sees exactly (measured on the drawn physics).

Layout written (what `model_export.data.calandra` reads): `<out>/<object>.h5`, one file per object
instance, a list of grasps as groups `"0"`, `"1"`, ...; each group holds `kinectA_rgb_during`,
`gelsightA_during`, `gelsightB_during` (JPEG-encoded bytes as uint8 arrays) and `is_gripping`
(1 = the object was lifted); `object_name` as a file attribute. `train.txt` / `test.txt` list
sample ids `<object>.h5/<grasp>`, split by object (no object in both).
"""

from __future__ import annotations

import json
import logging
import math
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from model_export.materials import CATEGORIES, FEELS
from model_export.surfaces import pattern_field, pixel_grid
from model_export.synth import (
    VISUAL_HW,
    WORK_DIV,
    load_calib,
    make_instance,
    render_visual,
    shade_tactile,
)

logger = logging.getLogger(__name__)

G = 9.81
# Coulomb friction of the material's surface against the gel's skin, by feel.
FRICTION = {
    "flat": 0.35,
    "orange": 0.5,
    "fine_grain": 0.75,
    "bumps": 0.6,
    "coarse_grain": 0.8,
    "rubber": 1.1,
    "weave_fine": 0.6,
    "weave_coarse": 0.7,
    "soil": 0.55,
    "sand": 0.65,
    "grass": 0.5,
    "leaf": 0.45,
    "wood": 0.5,
    "bark": 0.85,
    "cells": 0.6,
    "hatch": 0.55,
}
# Density in g/cm^3 of a hollow or solid object of the material, by look (shared looks, shared rho).
DENSITY = {
    "grey_speckle": 1.8,
    "plastic": 0.7,
    "glass": 1.2,
    "wood": 1.0,
    "metal": 2.0,
    "brick": 1.8,
    "tile": 1.6,
    "leather": 0.6,
    "fabric": 0.3,
    "paper": 0.4,
    "soil": 1.4,
    "green": 0.3,
    "gravel": 1.8,
    "other": 0.8,
}
PX_PER_MM = 1.6  # camera scale at the table
FORCE_N = (1.5, 10.0)  # per-jaw normal force: the range of the patch model below
GENTLE_N, FIRM_N = (1.5, 3.0), (6.0, 10.0)  # the two force settings, log-uniform within each
CENTRED, OFF_CENTRE = (0.0, 0.06), (0.2, 0.42)  # offset from the centre of mass, in object lengths
PATCH_MM = (1.6, 5.0)  # contact radius at the two ends of the force range (a ~ N^0.6)
SHEAR_PX = 14.0  # marker shift at slip, full-resolution sensor pixels


@dataclass(frozen=True)
class Grasp:
    """One grasp attempt: the object, where and how hard it was gripped, and what happened."""

    material: int
    length_mm: float
    height_mm: float
    density: float  # g/cm^3
    mass_kg: float
    friction: float
    force_n: float  # per jaw
    offset_mm: float  # from the centre of mass along the object's length
    patch_mm: float  # contact radius
    load_ratio: float  # m g / (2 mu N): tangential load over capacity, translation only
    success: bool


def patch_radius(force_n: float) -> float:
    lo, hi = FORCE_N
    a_lo, a_hi = PATCH_MM
    return a_lo * (force_n / lo) ** (math.log(a_hi / a_lo) / math.log(hi / lo))


def holds(mass_kg: float, friction: float, force_n: float, offset_mm: float, patch_mm: float) -> bool:
    """Friction against the weight and the torque of the offset (module docstring)."""
    return mass_kg * G * (1.0 + 1.5 * offset_mm / patch_mm) <= 2.0 * friction * force_n


def draw_grasp(material: int, rng: np.random.Generator) -> Grasp:
    look, feel = CATEGORIES[material][1], CATEGORIES[material][2]
    length = rng.uniform(40, 120)
    height = rng.uniform(30, 60)
    density = DENSITY[look] * rng.uniform(0.85, 1.15)
    mass = density * length * height * height / 1000.0 / 1000.0  # cm^3 x g/cm^3 -> kg
    friction = FRICTION[feel] * rng.uniform(0.9, 1.1)
    force = math.exp(rng.uniform(*np.log(FIRM_N if rng.random() < 0.5 else GENTLE_N)))
    offset = rng.uniform(*(CENTRED if rng.random() < 0.5 else OFF_CENTRE)) * length
    patch = patch_radius(force)
    ratio = mass * G / (2 * friction * force)
    return Grasp(
        material,
        float(length),
        float(height),
        float(density),
        float(mass),
        float(friction),
        float(force),
        float(offset),
        float(patch),
        float(ratio),
        holds(mass, friction, force, offset, patch),
    )


# -- rendering --------------------------------------------------------------------------------
def render_camera(grasp: Grasp, texture_bgr: np.ndarray, side: int, rng: np.random.Generator) -> np.ndarray:
    """The scene from the front: table, the object (its material's look), the gripper closing on it.

    `side` is +1/-1: which side of the centre the fingers close on. -> (240, 320, 3) uint8 BGR."""
    h, w = VISUAL_HW
    img = np.full((h, w, 3), rng.uniform(0.55, 0.75), np.float32)
    img[int(h * 0.8) :] *= 0.8  # table edge
    img += rng.standard_normal((h, w, 1)).astype(np.float32) * 0.01
    obj_w, obj_h = int(grasp.length_mm * PX_PER_MM), int(grasp.height_mm * PX_PER_MM)
    cx = int(w / 2 + rng.uniform(-20, 20))
    x0, y1 = cx - obj_w // 2, int(h * 0.8)
    y0 = y1 - obj_h
    img[y0:y1, max(x0, 0) : min(x0 + obj_w, w)] = texture_bgr[y0:y1, max(x0, 0) : min(x0 + obj_w, w)] / 255.0
    cv2.rectangle(img, (x0, y0), (x0 + obj_w, y1), (0.1, 0.1, 0.1), 1)
    gx = int(cx + side * grasp.offset_mm * PX_PER_MM)
    finger = 14
    grip_y = y0 + obj_h // 3  # the fingers cover the top third of the object's face
    cv2.rectangle(img, (gx - 30, 0), (gx + 30, max(y0 - 18, 4)), (0.2, 0.2, 0.22), -1)  # wrist and palm
    cv2.rectangle(img, (gx - finger // 2, max(y0 - 18, 4)), (gx + finger // 2, grip_y), (0.12, 0.12, 0.14), -1)
    img = cv2.GaussianBlur(img, (0, 0), 0.6)
    img += rng.standard_normal(img.shape).astype(np.float32) * 0.01
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


def jaw_deformation(grasp: Grasp, rng: np.random.Generator, h: int, w: int, pixmm: float) -> np.ndarray:
    """Indentation (mm, work resolution) of one jaw: the object's face, textured, pressed with N.

    The face is a gentle dome (radius R) so that the contact radius a = sqrt(R delta) matches the
    force's patch; the material's feel adds its texture."""
    feel = FEELS[CATEGORIES[grasp.material][2]]
    pix = pixmm * WORK_DIV
    radius_mm = 25.0
    depth = grasp.patch_mm**2 / (2 * radius_mm)
    relief = pattern_field(feel.pattern, rng, (h, w), feel.period_mm / pix) * feel.amp_mm * 0.6
    cy, cx = rng.uniform(0.42, 0.58) * h, rng.uniform(0.42, 0.58) * w
    yy, xx = pixel_grid(h, w)
    surface = -((yy - cy) ** 2 + (xx - cx) ** 2) * pix * pix / (2 * radius_mm) + relief
    pressed = np.maximum(surface - (surface.max() - depth), 0).astype(np.float32)
    return cv2.GaussianBlur(pressed, (0, 0), 1.5)


def sheared_markers(
    shape: tuple[int, int], deform: np.ndarray, shear_px: float, rng: np.random.Generator
) -> np.ndarray:
    """Marker dots on a grid; inside the contact they move down by the shear (the weight's pull)."""
    H, W = shape
    weight = cv2.GaussianBlur((deform > 1e-4).astype(np.float32), (0, 0), 8.0)
    step = rng.uniform(38, 44)
    mask = np.zeros((H, W), np.float32)
    for y in np.arange(step / 2, H, step):
        for x in np.arange(step / 2, W, step):
            wy, wx = min(int(y) // WORK_DIV, weight.shape[0] - 1), min(int(x) // WORK_DIV, weight.shape[1] - 1)
            dy = shear_px * weight[wy, wx]
            cv2.circle(mask, (int(x), int(y + dy)), 4, 1.0, -1, lineType=cv2.LINE_AA)
    return 1.0 - 0.55 * cv2.GaussianBlur(mask, (0, 0), 1.0)


def render_jaw(grasp: Grasp, rng: np.random.Generator, sensor: str) -> np.ndarray:
    """One jaw's GelSight frame during the grasp -> (480, 640, 3) uint8 in the sensor's channel order."""
    calib = load_calib(sensor)
    H, W = calib.background.shape[:2]
    deform = jaw_deformation(grasp, rng, H // WORK_DIV, W // WORK_DIV, calib.pixmm)
    img = cv2.resize(shade_tactile(deform, calib), (W, H), interpolation=cv2.INTER_LINEAR)
    img += calib.background
    shear = SHEAR_PX * min(grasp.load_ratio, 1.2) * rng.uniform(0.85, 1.15)
    img *= sheared_markers((H, W), deform, shear, rng)[..., None]
    img += rng.standard_normal(img.shape).astype(np.float32) * 0.008
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


# -- the data set on disk ---------------------------------------------------------------------
@dataclass(frozen=True)
class ObjectPlan:
    name: str  # file stem
    material: int
    seed: int
    grasps: int


def plan_objects(n: int, seed: int, per_object: int) -> list[ObjectPlan]:
    count = math.ceil(n / per_object)
    plans = []
    for i in range(count):
        k = min(per_object, n - i * per_object)
        material = i % len(CATEGORIES)
        plans.append(
            ObjectPlan(
                f"obj{seed:03d}_{i:04d}_{CATEGORIES[material][0].lower().replace(' ', '_')}",
                material,
                seed * 1_000_003 + i,
                k,
            )
        )
    return plans


def _encode(img_bgr: np.ndarray) -> np.ndarray:
    ok, buf = cv2.imencode(".jpg", img_bgr, [cv2.IMWRITE_JPEG_QUALITY, 90])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.reshape(-1)


def _write_object(args: tuple[ObjectPlan, str, str]) -> list[dict[str, object]]:
    """Render and write one object's grasps into `<out>/<name>.h5`; returns their physics."""
    import h5py

    plan, sensor, out = args
    rng = np.random.default_rng(plan.seed)
    inst = make_instance(plan.material, plan.name, plan.seed)
    rows = []
    with h5py.File(Path(out) / f"{plan.name}.h5", "w") as f:
        f.attrs["object_name"] = plan.name
        for k in range(plan.grasps):
            grasp = draw_grasp(plan.material, rng)
            g = f.create_group(str(k))
            look = render_visual(inst, rng)
            g["kinectA_rgb_during"] = _encode(render_camera(grasp, look, int(rng.choice([-1, 1])), rng))
            g["gelsightA_during"] = _encode(render_jaw(grasp, rng, sensor))
            g["gelsightB_during"] = _encode(render_jaw(grasp, rng, sensor))
            g["is_gripping"] = np.int8(grasp.success)
            rows.append({"id": f"{plan.name}.h5/{k}", **asdict(grasp)})
    return rows


def sense_only_accuracy(rows: list[dict[str, object]], seed: int = 0, k: int = 15) -> dict[str, float]:
    """How often each sense alone could call the outcome with what it sees *exactly*.

    A k-nearest-neighbour vote on the quantities a sense observes (logs, standardised; the material
    must match), fitted on one half of the grasps and measured on the other. An estimate of what a
    perfect reader of that sense could reach on this physics, not of a trained model."""
    seen = {
        "vision_only": ("length_mm", "height_mm", "offset_mm"),
        "touch_only": ("force_n", "load_ratio"),
        "vision_and_touch": ("length_mm", "height_mm", "offset_mm", "force_n"),
    }
    y = np.array([bool(r["success"]) for r in rows])
    material = np.array([int(r["material"]) for r in rows])  # type: ignore[call-overload]
    order = np.random.default_rng(seed).permutation(len(rows))
    fit, held = order[: len(rows) // 2], order[len(rows) // 2 :]
    out = {"success_rate": float(y.mean())}
    for sense, keys in seen.items():
        x = np.log(np.array([[float(r[key]) for key in keys] for r in rows]) + 1e-3)  # type: ignore[arg-type]
        x = (x - x.mean(0)) / (x.std(0) + 1e-9)
        d = ((x[held, None, :] - x[None, fit, :]) ** 2).sum(-1)
        d += 1e6 * (material[held, None] != material[None, fit])
        nearest = np.argsort(d, axis=1)[:, :k]
        pred = y[fit][nearest].mean(1) >= 0.5
        out[sense] = float((pred == y[held]).mean())
    return out


def write_splits(out: Path, rows: list[dict[str, object]], test_fraction: float, seed: int) -> None:
    objects = sorted({str(r["id"]).split("/", 1)[0] for r in rows})
    rng = np.random.default_rng(seed + 17)
    test = set(rng.choice(objects, size=int(round(len(objects) * test_fraction)), replace=False).tolist())
    for split in ("train", "test"):
        ids = [str(r["id"]) for r in rows if (str(r["id"]).split("/", 1)[0] in test) == (split == "test")]
        (out / f"{split}.txt").write_text("".join(f"{i}\n" for i in ids))


def generate_grasps(
    out: Path,
    n: int,
    seed: int,
    sensor: str = "gelsight",
    per_object: int = 8,
    test_fraction: float = 0.2,
    workers: int = 2,
    progress: bool = True,
) -> dict[str, object]:
    """Write n grasps under `out` in the Calandra layout; returns timing and the design's figures."""
    import time

    from tqdm import tqdm

    load_calib(sensor)
    out.mkdir(parents=True, exist_ok=True)
    plans = plan_objects(n, seed, per_object)
    start = time.perf_counter()
    rows: list[dict[str, object]] = []
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(
        max_workers=workers, mp_context=context, initializer=cv2.setNumThreads, initargs=(1,)
    ) as pool:
        for part in tqdm(
            pool.map(_write_object, [(p, sensor, str(out)) for p in plans]),
            total=len(plans),
            disable=not progress,
            desc=f"synth grasp {sensor}",
            unit="object",
        ):
            rows.extend(part)
    elapsed = time.perf_counter() - start
    write_splits(out, rows, test_fraction, seed)
    design = {
        "n": n,
        "seed": seed,
        "sensor": sensor,
        "per_object": per_object,
        "generator": "model_export.grasp_synth",
        "rule": "m g (1 + 1.5 d / a) <= 2 mu N",
        "sense_only_accuracy": sense_only_accuracy(rows),
    }
    (out / "design.json").write_text(json.dumps(design, indent=2) + "\n")
    (out / "grasps.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return {"grasps": n, "seconds": elapsed, "grasps_per_s": n / elapsed, **design["sense_only_accuracy"]}
