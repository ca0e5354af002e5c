"""The synthetic generator and the Touch-and-Go loader."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from model_export.data.tag import labels_of, load_pairs, read_category_names, read_split
from model_export.materials import CATEGORIES, FEELS, LOOKS, hardness_of, texture_of
from model_export.synth import generate, plan_samples


def digest(folder: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*.jpg")) + sorted(folder.glob("*.txt")):
        h.update(p.relative_to(folder).as_posix().encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def test_generator_is_deterministic_per_seed(tmp_path: Path) -> None:
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    generate(a, n=12, seed=7, contacts=3, workers=1, progress=False)
    generate(b, n=12, seed=7, contacts=3, workers=2, progress=False)
    generate(c, n=12, seed=8, contacts=3, workers=1, progress=False)
    assert digest(a) == digest(b)
    assert digest(a) != digest(c)


def test_layout_is_touch_and_go(synth_dir: Path) -> None:
    line = (synth_dir / "train.txt").read_text().splitlines()[0]
    rel, label = line.split(",")
    folder, frame = rel.split("/")
    assert len(folder) == 15
    assert folder[8] == "_"
    assert len(frame) == len("0000033833.jpg")
    assert (synth_dir / folder / "video_frame" / frame).exists()
    assert (synth_dir / folder / "gelsight_frame" / frame).exists()
    assert 0 <= int(label) < 20
    names = read_category_names(synth_dir)
    assert names[0] == "Concrete"
    assert len(names) == 20


def test_frames_have_the_sensor_resolution(synth_dir: Path) -> None:
    import cv2

    rel = (synth_dir / "train.txt").read_text().split(",")[0]
    folder, frame = rel.split("/")
    tactile = cv2.imread(str(synth_dir / folder / "gelsight_frame" / frame))
    assert tactile.shape == (480, 640, 3)


def test_labels_are_consistent_with_materials() -> None:
    assert len(CATEGORIES) == 20
    assert len({n for n, _, _ in CATEGORIES}) == 20
    for i, (_, look, feel) in enumerate(CATEGORIES):
        assert look in LOOKS
        assert feel in FEELS
        assert hardness_of(i) == (0 if FEELS[feel].hard else 1)
    # Neither modality alone separates every class: some share a look, some share a feel.
    looks = [look for _, look, _ in CATEGORIES]
    feels = [feel for _, _, feel in CATEGORIES]
    assert len(set(looks)) < 20
    assert len(set(feels)) < 20
    assert len(set(zip(looks, feels, strict=True))) == 20  # but together they do
    assert {texture_of(i) for i in range(20)} == {0, 1}
    assert {hardness_of(i) for i in range(20)} == {0, 1}


def test_hardness_sets_depth_and_contact_area() -> None:
    from model_export.synth import gel_deformation, load_calib

    calib = load_calib("gelsight")
    stats: dict[int, list[tuple[float, float]]] = {0: [], 1: []}
    for s in plan_samples(60, seed=3, contacts=1):
        deform = gel_deformation(s.instance, np.random.default_rng([s.instance.seed, 0]), calib)
        stats[hardness_of(s.instance.material)].append((float((deform > 1e-4).mean()), float(deform.max())))
    hard, soft = np.array(stats[0]).mean(0), np.array(stats[1]).mean(0)
    assert soft[0] > hard[0]  # a soft object spreads over a larger contact area ...
    assert hard[1] > 1.5 * soft[1]  # ... while a hard one indents the gel deeper


def test_loader_reads_split_and_labels(synth_dir: Path) -> None:
    items = read_split(synth_dir, "train")
    test_items = read_split(synth_dir, "test")
    assert items
    assert test_items
    assert not {i.instance for i in items} & {i.instance for i in test_items}  # split by instance
    labels = labels_of(items)
    assert set(labels) == {"category", "hardness", "texture"}
    for item in items:
        assert item.labels["hardness"] == hardness_of(item.category)
        assert item.labels["texture"] == texture_of(item.category)
    v, t = load_pairs(synth_dir, items[:4], (64, 64), cache=False, progress=False)
    assert v.shape == t.shape == (4, 64, 64, 3)
    assert v.dtype == np.uint8


def test_loader_on_a_hand_made_tree(tmp_path: Path, gelsight_frames: np.ndarray) -> None:
    import cv2

    for folder, frame in (("20220601_182052", "0000033833"), ("20220602_101010", "0000000007")):
        for sub, img in (("video_frame", gelsight_frames[0]), ("gelsight_frame", gelsight_frames[1])):
            (tmp_path / folder / sub).mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(tmp_path / folder / sub / f"{frame}.jpg"), img)
    (tmp_path / "train.txt").write_text("20220601_182052/0000033833.jpg,3\n20220602_101010/0000000007.jpg,9\n")
    (tmp_path / "train_rough.txt").write_text("20220601_182052/0000033833.jpg,1\n20220602_101010/0000000007.jpg,0\n")
    items = read_split(tmp_path, "train")
    assert [i.labels for i in items] == [
        {"category": 3, "hardness": hardness_of(3), "texture": 1},
        {"category": 9, "hardness": hardness_of(9), "texture": 0},
    ]
    v, t = load_pairs(tmp_path, items, (224, 224), cache=False, progress=False)
    assert v.shape == (2, 224, 224, 3)
    (tmp_path / "train_rough.txt").write_text("20220601_182052/0000033833.jpg,1\n")
    with pytest.raises(ValueError, match="lacks 1 paths"):
        read_split(tmp_path, "train")
    with pytest.raises(FileNotFoundError, match="Touch-and-Go"):
        read_split(tmp_path, "val")


def test_located_touch_puts_the_contact_where_the_camera_sees_the_touched_surface() -> None:
    from model_export.synth import distractor_of, gel_deformation, load_calib, make_instance, render_located

    rng = np.random.default_rng(0)
    glass = [i for i, c in enumerate(CATEGORIES) if c[0] == "Glass"][0]
    assert CATEGORIES[distractor_of(glass, rng)][2] == CATEGORIES[glass][2]  # Metal: the same "flat" feel
    calib = load_calib("gelsight")
    inst = make_instance(glass, "20220601_000000", 3)
    deform = gel_deformation(inst, np.random.default_rng(1), calib, centre=(0.35, 0.65))
    h, w = deform.shape
    ys, xs = np.nonzero(deform > 0.5 * deform.max())
    assert abs(ys.mean() / h - 0.35) < 0.06
    assert abs(xs.mean() / w - 0.65) < 0.06

    sample = plan_samples(1, seed=4, contacts=1)[0]
    visual, tactile = render_located(sample, "gelsight", np.random.default_rng(2))
    again = render_located(sample, "gelsight", np.random.default_rng(2))
    assert visual.shape == (240, 320, 3)
    assert tactile.shape == (480, 640, 3)
    assert np.array_equal(visual, again[0])
    assert np.array_equal(tactile, again[1])
    left, right = visual[:, :100].astype(float), visual[:, -100:].astype(float)
    assert abs(left.mean() - right.mean()) + abs(left.std() - right.std()) > 1  # two surfaces side by side


@pytest.mark.torch
def test_located_data_trains_with_one_warp_for_both_streams(tmp_path: Path) -> None:
    """On located-touch data an independent flip would put the contact on the other side of the
    camera view in half the pairs, and the twin categories could not be learned."""
    import json

    import torch

    from model_export.config import preset
    from model_export.training.augment import augment_pair
    from model_export.training.inputs import specs_for
    from model_export.training.loop import resolve_tied_geometry
    from model_export.training.options import TrainConfig

    (tmp_path / "synth.json").write_text(json.dumps({"sensor": "gelsight", "located_touch": True}))
    assert resolve_tied_geometry(TrainConfig(data=tmp_path, out=tmp_path)).tied_geometry is True
    assert resolve_tied_geometry(TrainConfig(data=tmp_path / "none", out=tmp_path)).tied_geometry is False
    assert resolve_tied_geometry(TrainConfig(data=tmp_path, out=tmp_path, tied_geometry=False)).tied_geometry is False

    spot = torch.zeros(64, 3, 32, 32)
    spot[:, :, 8:12, 4:8] = 5.0  # a bright patch on the left, in both streams
    specs = specs_for(preset("tiny"))

    def sides_agree(tied: bool) -> torch.Tensor:
        opts = TrainConfig(data=tmp_path, out=tmp_path, tied_geometry=tied)
        v, t = augment_pair(spot.clone(), spot.clone(), None, specs[1], torch.Generator().manual_seed(0), opts)
        return (v[:, 0, :, :16].sum((1, 2)) > v[:, 0, :, 16:].sum((1, 2))) == (
            t[:, 0, :, :16].sum((1, 2)) > t[:, 0, :, 16:].sum((1, 2))
        )

    assert bool(sides_agree(tied=True).all())
    assert not bool(sides_agree(tied=False).all())  # independent flips: some pairs disagree


def test_halves_layout_keeps_the_contact_clear_of_a_middle_seam() -> None:
    from model_export.synth import LOCATED_LAYOUTS, render_located

    halves = LOCATED_LAYOUTS["halves"]
    for i, sample in enumerate(plan_samples(6, seed=5, contacts=1)):
        visual, _ = render_located(sample, "gelsight", np.random.default_rng(i), halves)
        assert (visual[:, 160] == 40).all()  # the grey seam line at 50% of 320 px
    default = render_located(plan_samples(1, seed=4, contacts=1)[0], "gelsight", np.random.default_rng(2))
    again = render_located(
        plan_samples(1, seed=4, contacts=1)[0], "gelsight", np.random.default_rng(2), LOCATED_LAYOUTS["jittered"]
    )
    assert np.array_equal(default[0], again[0])  # the default layout is jittered


def test_halves_left_layout_always_touches_the_left_surface(monkeypatch: pytest.MonkeyPatch) -> None:
    """The curriculum's first stage: the same pairs as `halves`, with the touched surface (and so the
    contact) moved to the left where `halves` drew the right."""
    from model_export import synth

    centres: list[tuple[float, float]] = []
    render_tactile = synth.render_tactile

    def recording(
        inst: synth.Instance, rng: np.random.Generator, sensor: str, centre: tuple[float, float] | None = None
    ) -> np.ndarray:
        assert centre is not None
        centres.append(centre)
        return render_tactile(inst, rng, sensor, centre)

    monkeypatch.setattr(synth, "render_tactile", recording)
    moved = 0
    for i, sample in enumerate(plan_samples(6, seed=5, contacts=1)):
        either = synth.render_located(sample, "gelsight", np.random.default_rng(i), synth.LOCATED_LAYOUTS["halves"])
        left = synth.render_located(sample, "gelsight", np.random.default_rng(i), synth.LOCATED_LAYOUTS["halves-left"])
        assert 0.3 <= centres[-1][1] <= 0.4  # the contact in the left half, 10% clear of the seam
        assert (left[0][:, 160] == 40).all()  # the seam stays in the middle
        moved += not np.array_equal(either[0], left[0])
    assert 0 < moved < 6  # halves drew the right side for some of these pairs, the left for others


def test_twins_only_plans_instances_of_the_twin_feel_categories_round_robin() -> None:
    from model_export.materials import TWIN_FEEL_IDS

    samples = plan_samples(32, seed=3, contacts=2, materials=TWIN_FEEL_IDS)
    assert [s.instance.material for s in samples[::2]] == [*TWIN_FEEL_IDS, *TWIN_FEEL_IDS]


@pytest.mark.torch
def test_twins_first_draws_only_the_twin_feel_categories(tmp_path: Path) -> None:
    from model_export.config import preset
    from model_export.data.pairs import PairSet
    from model_export.materials import CATEGORY_NAMES, TWIN_FEEL_IDS
    from model_export.training.batches import twin_pairs
    from model_export.training.inputs import specs_for
    from model_export.training.options import TrainConfig

    n = 200
    categories = np.arange(n) % len(CATEGORY_NAMES)
    frames = np.zeros((n, 32, 32, 3), np.uint8)
    data = PairSet(
        [str(i) for i in range(n)],
        [str(i) for i in range(n)],
        frames,
        frames,
        {"category": categories},
        {"category": list(CATEGORY_NAMES)},
    )
    specs = specs_for(preset("tiny"))
    batches = twin_pairs(data, specs, TrainConfig(data=tmp_path, out=tmp_path, batch_size=16, twins_first=10))
    drawn = np.concatenate([batches.next()[2]["category"].numpy() for _ in range(20)])
    assert set(drawn) == set(TWIN_FEEL_IDS)  # every twin category, and nothing else
    assert len(TWIN_FEEL_IDS) == 8

    renamed = PairSet(data.ids, data.groups, frames, frames, data.labels, {"category": [f"c{i}" for i in range(20)]})
    with pytest.raises(ValueError, match="needs the generator's 20 categories"):
        twin_pairs(renamed, specs, TrainConfig(data=tmp_path, out=tmp_path, twins_first=10))
