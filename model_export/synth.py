"""Synthetic visuotactile materials written in the Touch-and-Go layout.

Visual: a camera view of a material surface (albedo pattern, height-derived shading under a random
light, random scale/rotation/perspective, blur, noise). Tactile: the Taxim optical model shaded with
the real GelSight calibration that the `taxim` package ships: the surface, on a curved object, is
pressed into the gel; the gel's deformation is smoothed, its gradients binned by magnitude and
direction, the per-bin polynomials give the colour change, which is added to the sensor's real
no-contact frame; then markers displaced by the deformation, and sensor noise.

By default the two are rendered independently: the camera's view is warped at random and the
contact lands anywhere on the gel, so nothing ties a camera location to a tactile location.
`located=True` (`synth --located-touch`, for the positional-encoding ablations of models/ABLATIONS.md)
ties them: the camera sees two surfaces side by side, the touched material and a distractor that
feels the same where the material table has one (Glass/Metal, Plastic/Tile, Leather/Paper,
Brick/Gravel), split by a vertical line; the gel's contact is centred at the touched point's
place in the camera frame (both in normalised coordinates). Which of the two looks is the label
then follows only from where the contact sits: a model must align positions across modalities.
`LOCATED_LAYOUTS` says where the seam and the contact may fall.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import math
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from functools import cache
from importlib import resources
from pathlib import Path

import cv2
import numpy as np

from model_export.materials import CATEGORIES, FEELS, LOOKS, hardness_of, texture_of
from model_export.surfaces import pattern_field, pixel_grid, smooth_noise

logger = logging.getLogger(__name__)

VISUAL_HW = (240, 320)  # the camera frame written to video_frame/
WORK_DIV = 2  # tactile physics runs at half the sensor resolution, colour is upsampled
SENSORS = ("gelsight", "gelsight_mini")


# -- calibration ------------------------------------------------------------------------------
@dataclass(frozen=True)
class SensorCalib:
    background: np.ndarray  # (H, W, 3) float32 on [0, 1], channel order as stored (BGR)
    poly: np.ndarray  # (3, 125, 125, 6) colour polynomials per (magnitude, direction) bin, on [0, 1]
    pixmm: float  # mm per full-resolution pixel
    features: np.ndarray  # (h, w, 6) [x^2, y^2, xy, x, y, 1] at work resolution, full-res coords


@cache
def load_calib(sensor: str) -> SensorCalib:
    if sensor not in SENSORS:
        raise ValueError(f"unknown sensor {sensor!r}; choose one of {', '.join(SENSORS)}")
    root = resources.files("taxim") / "calib" / sensor
    with resources.as_file(root) as folder:
        data = np.load(folder / "dataPack.npz")
        poly = np.load(folder / "polycalib.npz")
        params = json.loads((folder / "params.json").read_text())
        background = data["f0"].astype(np.float32) / 255.0
        coeffs = np.stack([poly["grad_r"], poly["grad_g"], poly["grad_b"]]).astype(np.float32) / 255.0
    H, W = background.shape[:2]
    h, w = H // WORK_DIV, W // WORK_DIV
    yy, xx = np.meshgrid(
        np.arange(h, dtype=np.float32) * WORK_DIV, np.arange(w, dtype=np.float32) * WORK_DIV, indexing="ij"
    )
    features = np.stack([xx * xx, yy * yy, xx * yy, xx, yy, np.ones_like(xx)], axis=-1)
    return SensorCalib(background, coeffs, float(params["sensor"]["pixmm"]), features)


def real_frames(sensor: str) -> np.ndarray:
    """The genuine sensor frames taxim ships: (K, 480, 640, 3) uint8, no-contact frame first."""
    root = resources.files("taxim") / "calib" / sensor / "dataPack.npz"
    with resources.as_file(root) as path:
        data = np.load(path)
        return np.concatenate([data["f0"][None], data["imgs"]])


# -- instances and contacts -------------------------------------------------------------------
@dataclass(frozen=True)
class Instance:
    """One physical object: a material with its own colour, scale and shape."""

    material: int
    key: str  # folder name, YYYYMMDD_HHMMSS, unique per (seed, instance)
    seed: int
    rgb: tuple[float, float, float]
    look_scale: float
    feel_scale: float
    amp_scale: float
    radius_mm: float  # curvature of the object where it touches the gel


def make_instance(material: int, key: str, seed: int) -> Instance:
    rng = np.random.default_rng(seed)
    look = LOOKS[CATEGORIES[material][1]]
    hard = FEELS[CATEGORIES[material][2]].hard
    rgb = np.asarray(look.rgb)
    if look.hue_jitter >= 0.5:  # any colour: plastics, fabrics
        rgb = rng.uniform(0.1, 0.9, 3)
    else:
        rgb = np.clip(rgb + rng.normal(0, look.hue_jitter, 3), 0.02, 0.98)
    radius = rng.uniform(6, 14) if hard else rng.uniform(14, 30)
    return Instance(
        material,
        key,
        seed,
        tuple(float(c) for c in rgb),
        float(rng.uniform(0.75, 1.35)),
        float(rng.uniform(0.8, 1.25)),
        float(rng.uniform(0.75, 1.3)),
        float(radius),
    )


def render_visual(inst: Instance, rng: np.random.Generator) -> np.ndarray:
    """A camera view of the instance's surface -> (240, 320, 3) uint8 BGR (for cv2.imwrite)."""
    look = LOOKS[CATEGORIES[inst.material][1]]
    side = 384
    scale = inst.look_scale * rng.uniform(0.8, 1.25)
    height = pattern_field(look.pattern, rng, (side, side), look.period_px * scale)
    detail = smooth_noise(rng, (side, side), 3.0)
    albedo = (
        np.asarray(inst.rgb, np.float32)[None, None] * (1 + look.contrast * (0.6 * height + 0.15 * detail))[..., None]
    )
    gy, gx = np.gradient(cv2.GaussianBlur(height, (0, 0), 1.0) * look.relief * 4)
    light = rng.normal(size=3) * np.array([1, 1, 0.3]) + np.array([0, 0, 1.5])
    light /= np.linalg.norm(light)
    shade = (-gx * light[0] - gy * light[1] + light[2]) / np.sqrt(gx**2 + gy**2 + 1)
    img = albedo * (0.35 + 0.75 * np.clip(shade, 0, 1.5))[..., None] * rng.uniform(0.7, 1.2)
    if look.pattern == "glossy":  # a broad specular highlight
        cy, cx = rng.uniform(0.2, 0.8, 2) * side
        yy, xx = pixel_grid(side, side)
        img += 0.35 * np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * (side * 0.15) ** 2))[..., None]
    img = camera_warp(np.clip(img, 0, 1), rng)
    img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.3, 1.5))
    img += rng.standard_normal(img.shape, dtype=np.float32) * rng.uniform(0.005, 0.03)
    return (np.clip(img, 0, 1)[..., ::-1] * 255 + 0.5).astype(np.uint8)


def camera_warp(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Random rotation, zoom and perspective tilt of a square texture into the camera frame."""
    side = img.shape[0]
    h, w = VISUAL_HW
    margin = side * 0.12
    jitter = rng.uniform(-margin, margin, (4, 2)).astype(np.float32)
    inner = (
        np.float32([[margin, margin], [side - margin, margin], [side - margin, side - margin], [margin, side - margin]])
        + jitter * 0.8
    )
    angle = rng.uniform(0, 2 * math.pi)
    centre = np.float32([side / 2, side / 2])
    rot = np.float32([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    inner = (inner - centre) @ rot.T * 0.7 + centre
    dst = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
    M = cv2.getPerspectiveTransform(inner.astype(np.float32), dst)
    return cv2.warpPerspective(img, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def gel_deformation(
    inst: Instance, rng: np.random.Generator, calib: SensorCalib, centre: tuple[float, float] | None = None
) -> np.ndarray:
    """Gel indentation in mm at work resolution: the object's surface pressed into the gel, centred
    at `centre` (y, x in [0, 1] of the frame) or at random near the middle."""
    feel = FEELS[CATEGORIES[inst.material][2]]
    H, W = calib.background.shape[:2]
    h, w = H // WORK_DIV, W // WORK_DIV
    pix = calib.pixmm * WORK_DIV  # mm per work pixel
    period_px = feel.period_mm * inst.feel_scale / pix
    # A soft object yields: its texture flattens and it spreads over a larger area at shallower depth.
    compliance = 1.0 if feel.hard else 0.55
    amp = feel.amp_mm * inst.amp_scale * compliance * rng.uniform(0.85, 1.15)
    relief = pattern_field(feel.pattern, rng, (h, w), period_px) * amp
    cy, cx = rng.uniform(0.3, 0.7) * h, rng.uniform(0.3, 0.7) * w
    if centre is not None:
        cy, cx = centre[0] * h, centre[1] * w
    yy, xx = pixel_grid(h, w)
    r2 = ((yy - cy) ** 2 + (xx - cx) ** 2) * pix * pix
    radius = inst.radius_mm * rng.uniform(0.85, 1.15)
    surface = -r2 / (2 * radius) + relief  # mm, towards the gel is positive
    depth = rng.uniform(0.5, 1.1) if feel.hard else rng.uniform(0.25, 0.6)
    pressed = np.maximum(surface - (surface.max() - depth), 0).astype(np.float32)
    # The elastomer cannot follow sharp relief: smooth as the gel's pyramid does (coarse to fine).
    sigma = 1.2 if feel.hard else 2.0
    return cv2.GaussianBlur(pressed, (0, 0), sigma)


def shade_tactile(deform_mm: np.ndarray, calib: SensorCalib) -> np.ndarray:
    """Taxim's polynomial shading: gel indentation (mm, work res) -> colour change (h, w, 3).

    Only pixels in contact are shaded; the rest keep the real background exactly."""
    delta = np.zeros((*deform_mm.shape, 3), np.float32)
    contact = deform_mm > 1e-4
    if not contact.any():
        return delta
    gy, gx = np.gradient(deform_mm / (calib.pixmm * WORK_DIV))  # in work pixels, so gradients are slopes
    gx, gy = gx[contact], gy[contact]
    bins = calib.poly.shape[1]
    mag = np.arctan(np.hypot(gx, gy))
    direction = np.arctan2(gy, gx)
    i_mag = np.clip((mag / (0.5 * math.pi / (bins - 1))).astype(np.int32), 0, bins - 1)
    i_dir = np.clip(((direction + math.pi) / (2 * math.pi / (bins - 1))).astype(np.int32), 0, bins - 1)
    coeffs = calib.poly[:, i_mag, i_dir]  # (3, n, 6) polynomial per contact pixel and channel
    delta[contact] = np.einsum("cnk,nk->nc", coeffs, calib.features[contact], optimize=True)
    return delta


def marker_shading(shape: tuple[int, int], deform_mm: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Multiplier (H, W) darkening marker dots on a regular grid, shifted by the gel's deformation."""
    H, W = shape
    gy, gx = np.gradient(cv2.GaussianBlur(deform_mm, (0, 0), 6.0))
    step = rng.uniform(38, 44)
    mask = np.zeros((H, W), np.float32)
    for y in np.arange(step / 2, H, step):
        for x in np.arange(step / 2, W, step):
            wy, wx = min(int(y) // WORK_DIV, gy.shape[0] - 1), min(int(x) // WORK_DIV, gy.shape[1] - 1)
            dx, dy = gx[wy, wx] * 600, gy[wy, wx] * 600
            cv2.circle(mask, (int(x + dx), int(y + dy)), 4, 1.0, -1, lineType=cv2.LINE_AA)
    mask = cv2.GaussianBlur(mask, (0, 0), 1.0)
    mask *= -0.55
    mask += 1.0
    return mask


def render_tactile(
    inst: Instance, rng: np.random.Generator, sensor: str, centre: tuple[float, float] | None = None
) -> np.ndarray:
    """A GelSight frame of one contact -> (480, 640, 3) uint8, channel order as the sensor's files."""
    calib = load_calib(sensor)
    deform = gel_deformation(inst, rng, calib, centre)
    H, W = calib.background.shape[:2]
    img = cv2.resize(shade_tactile(deform, calib), (W, H), interpolation=cv2.INTER_LINEAR)
    img += calib.background  # full-resolution work below is in place: these arrays are 3.7 MB each
    img *= marker_shading((H, W), deform, rng)[..., None]
    img *= rng.uniform(0.95, 1.05)
    noise = np.empty_like(img)
    cv2.setRNGSeed(int(rng.integers(2**31)))  # cv2's vectorised Gaussian, seeded from this sample's stream
    cv2.randn(noise, 0.0, 0.008)
    img += noise
    img *= 255.0
    img += 0.5
    np.clip(img, 0, 255, out=img)
    return img.astype(np.uint8)


def write_no_contact_frame(sensor: str, path: Path) -> None:
    """The sensor's genuine no-contact frame, as taxim ships it, to an image file (channel order as
    the rendered frames', so both decode alike): what a user captures with nothing touching the gel."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), real_frames(sensor)[0]):
        raise ValueError(f"could not write {path}: name it .png or .jpg")


# -- the data set on disk ---------------------------------------------------------------------
@dataclass(frozen=True)
class Sample:
    instance: Instance
    contact: int  # index of the touch on this instance
    frame: str  # 10-digit frame id

    @property
    def rel_path(self) -> str:
        return f"{self.instance.key}/{self.frame}.jpg"


def instance_key(seed: int, index: int) -> str:
    """A Touch-and-Go-style recording folder name, unique per (seed, index)."""
    stamp = dt.datetime(2022, 6, 1) + dt.timedelta(days=seed % 3000, seconds=index * 37)
    return stamp.strftime("%Y%m%d_%H%M%S")


def plan_samples(n: int, seed: int, contacts: int, materials: tuple[int, ...] | None = None) -> list[Sample]:
    """n pairs over `materials` (default all 20), `contacts` touches per instance, instances round-robin."""
    materials = materials or tuple(range(len(CATEGORIES)))
    samples = []
    n_instances = math.ceil(n / contacts)
    for i in range(n_instances):
        material = materials[i % len(materials)]
        inst = make_instance(material, instance_key(seed, i), seed * 1_000_003 + i)
        for c in range(contacts):
            if len(samples) == n:
                break
            samples.append(Sample(inst, c, f"{seed % 1000:03d}{i:04d}{c:03d}"))
    return samples


@dataclass(frozen=True)
class LocatedLayout:
    """Where located touch puts the seam between the two surfaces and the contact (fractions of the width)."""

    seam: tuple[float, float]  # the range the seam is drawn from
    gap: float  # the contact centre's least distance from the seam
    touched_left_only: bool = False  # a curriculum's first stage: the touched surface always on the left


LOCATED_LAYOUTS = {
    # The first located data: the seam anywhere in 40-60% of the width, the contact at least 4% clear
    # of it, so on a 6x6 patch grid the contact and the seam often share a patch column.
    "jittered": LocatedLayout(seam=(0.4, 0.6), gap=0.04),
    # The seam in the middle and the contact at 30-40% or 60-70%: which half was touched is plain on
    # any grid with an even number of columns; what is left to learn is the alignment itself.
    "halves": LocatedLayout(seam=(0.5, 0.5), gap=0.1),
    # halves with the touched surface (and so the contact) always on the left: the label is the left
    # look, which vision with a position code can learn alone. A first stage that breaks the
    # exclusive-or of `halves` (models/ABLATIONS.md, "a two-stage curriculum"); train it without the
    # mirroring flip (`train --augment 0`), which would move the touched surface to the right.
    "halves-left": LocatedLayout(seam=(0.5, 0.5), gap=0.1, touched_left_only=True),
}


def render_sample(sample: Sample, sensor: str, located: str = "") -> tuple[np.ndarray, np.ndarray]:
    """One pair; `located` a LOCATED_LAYOUTS name for located touch, "" for independent views."""
    rng = np.random.default_rng([sample.instance.seed, sample.contact])
    if located:
        return render_located(sample, sensor, rng, LOCATED_LAYOUTS[located])
    visual = render_visual(sample.instance, rng)
    tactile = render_tactile(sample.instance, rng, sensor)
    return visual, tactile


def distractor_of(material: int, rng: np.random.Generator) -> int:
    """A material that feels the same as `material` where the table has one, else any other."""
    feel = CATEGORIES[material][2]
    same_feel = [i for i, c in enumerate(CATEGORIES) if c[2] == feel and i != material]
    others = same_feel or [i for i in range(len(CATEGORIES)) if i != material]
    return int(rng.choice(others))


def render_located(
    sample: Sample, sensor: str, rng: np.random.Generator, layout: LocatedLayout = LOCATED_LAYOUTS["jittered"]
) -> tuple[np.ndarray, np.ndarray]:
    """The touched surface and a distractor side by side; the contact sits where the camera sees
    the touched surface (module docstring)."""
    inst = sample.instance
    other = make_instance(distractor_of(inst.material, rng), inst.key, int(rng.integers(2**31)))
    h, w = VISUAL_HW
    split = rng.uniform(*layout.seam)  # of the width
    touched_left = bool(rng.integers(2)) or layout.touched_left_only  # drawn either way: same stream
    # The touched point: inside the touched side, clear of the split, in the gel's central box.
    lo, hi = (0.3, split - layout.gap) if touched_left else (split + layout.gap, 0.7)
    centre = (float(rng.uniform(0.3, 0.7)), float(rng.uniform(lo, hi)))
    mine, theirs = render_visual(inst, rng), render_visual(other, rng)
    left = np.arange(w) < int(split * w)
    visual = np.where((left if touched_left else ~left)[None, :, None], mine, theirs)
    cv2.line(visual, (int(split * w), 0), (int(split * w), h), (40, 40, 40), 1)  # the seam between them
    tactile = render_tactile(inst, rng, sensor, centre)
    return visual, tactile


def _write_sample(args: tuple[Sample, str, str, str]) -> None:
    sample, sensor, out, located = args
    visual, tactile = render_sample(sample, sensor, located)
    root = Path(out) / sample.instance.key
    cv2.imwrite(str(root / "video_frame" / f"{sample.frame}.jpg"), visual, [cv2.IMWRITE_JPEG_QUALITY, 92])
    cv2.imwrite(str(root / "gelsight_frame" / f"{sample.frame}.jpg"), tactile, [cv2.IMWRITE_JPEG_QUALITY, 92])


def write_split_files(out: Path, samples: list[Sample], test_fraction: float, seed: int) -> None:
    """train/test split by instance (no object appears in both), plus rough labels and class names."""
    keys = sorted({s.instance.key for s in samples})
    rng = np.random.default_rng(seed + 17)
    test_keys = (
        set(rng.choice(keys, size=int(round(len(keys) * test_fraction)), replace=False).tolist())
        if test_fraction > 0
        else set()
    )
    for split in ("train", "test"):
        chosen = [s for s in samples if (s.instance.key in test_keys) == (split == "test")]
        (out / f"{split}.txt").write_text("".join(f"{s.rel_path},{s.instance.material}\n" for s in chosen))
        (out / f"{split}_rough.txt").write_text(
            "".join(f"{s.rel_path},{texture_of(s.instance.material)}\n" for s in chosen)
        )
    (out / "category_reference.txt").write_text("".join(f"{name}: {i}\n" for i, (name, _, _) in enumerate(CATEGORIES)))


def generate(
    out: Path,
    n: int,
    seed: int,
    sensor: str = "gelsight",
    contacts: int = 8,
    test_fraction: float = 0.2,
    workers: int = 2,
    progress: bool = True,
    located: bool = False,
    layout: str = "jittered",
    materials: tuple[int, ...] | None = None,
) -> dict[str, float]:
    """Write n pairs under `out` in the Touch-and-Go layout; returns timing figures. `located`:
    located touch, its seam and contact placed by LOCATED_LAYOUTS[layout]; `materials`: category ids
    to draw instances of (default all)."""
    import time

    from tqdm import tqdm

    load_calib(sensor)  # fail fast on a bad sensor name
    if layout not in LOCATED_LAYOUTS:
        raise ValueError(f"unknown located layout {layout!r}; known: {', '.join(LOCATED_LAYOUTS)}")
    samples = plan_samples(n, seed, contacts, materials)
    for key in {s.instance.key for s in samples}:
        (out / key / "video_frame").mkdir(parents=True, exist_ok=True)
        (out / key / "gelsight_frame").mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    jobs = [(s, sensor, str(out), layout if located else "") for s in samples]
    # spawn, not fork: forking a parent whose torch/OpenMP threads are running can deadlock the child
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(
        max_workers=workers, mp_context=context, initializer=cv2.setNumThreads, initargs=(1,)
    ) as pool:
        for _ in tqdm(
            pool.map(_write_sample, jobs, chunksize=8),
            total=len(jobs),
            disable=not progress,
            desc=f"synth {sensor}",
            unit="pair",
        ):
            pass
    elapsed = time.perf_counter() - start
    write_split_files(out, samples, test_fraction, seed)
    meta = {
        "n": n,
        "seed": seed,
        "sensor": sensor,
        "contacts": contacts,
        "test_fraction": test_fraction,
        "located_touch": located,
        **({"located_layout": layout} if located else {}),
        **({"materials": list(materials)} if materials else {}),
        "generator": "model_export.synth",
        "hardness": [hardness_of(i) for i in range(len(CATEGORIES))],
    }
    (out / "synth.json").write_text(json.dumps(meta, indent=2))
    return {"pairs": n, "seconds": elapsed, "pairs_per_s": n / elapsed}
