"""Loaders for the paper's other layouts (Calandra grasps, ObjectFolder Real, YCB-Slide) on small
hand-made trees of real encoded images, and the synthetic grasp generator's layout and physics."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from model_export.data.pairs import DataError, held_out
from model_export.data.samples import detect, load_set
from model_export.grasp_synth import draw_grasp, holds, render_camera
from tests.helpers import encode

SIZE = (64, 64)


@pytest.fixture(scope="module")
def camera_jpeg() -> bytes:
    """A real encoded camera frame of the grasp scene (the generator's renderer, JPEG)."""
    rng = np.random.default_rng(0)
    texture = np.full((240, 320, 3), 90, np.uint8)
    return encode(render_camera(draw_grasp(3, rng), texture, 1, rng), ".jpg")


def as_u8(data: bytes) -> np.ndarray:
    return np.frombuffer(data, np.uint8)


def rgb(frame_bgr: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(frame_bgr[..., ::-1])


# -- Calandra 2018 grasping (HDF5) ------------------------------------------------------------
def calandra_tree(root: Path, frames: np.ndarray, camera: bytes) -> None:
    """One file with a grasp at its top level (raw RGB arrays), one with a list of two grasps
    (JPEG/PNG bytes), and split files."""
    with h5py.File(root / "2017-06-01_grasp.h5", "w") as f:
        f["kinectA_rgb_during"] = rgb(cv2.imdecode(as_u8(camera), cv2.IMREAD_COLOR))
        f["gelsightA_during"] = rgb(frames[1])
        f["gelsightB_during"] = rgb(frames[2])
        f["is_gripping"] = True
    with h5py.File(root / "mug.h5", "w") as f:
        f.attrs["object_name"] = "mug"
        for k, (a, b, ok) in enumerate(((3, 4, 0), (5, 6, 1))):
            g = f.create_group(str(k))
            g["kinectA_rgb_during"] = as_u8(camera)
            g["gelsightA_during"] = as_u8(encode(frames[a], ".jpg"))
            g["gelsightB_during"] = as_u8(encode(frames[b], ".png"))
            g["is_gripping"] = np.int8(ok)
    (root / "train.txt").write_text("2017-06-01_grasp.h5\nmug.h5/0\n")
    (root / "test.txt").write_text("mug.h5/1\n")


def test_calandra_loader_stacks_both_jaws(tmp_path: Path, gelsight_frames: np.ndarray, camera_jpeg: bytes) -> None:
    calandra_tree(tmp_path, gelsight_frames, camera_jpeg)
    assert detect(tmp_path) == "calandra"
    train = load_set(tmp_path, "train", SIZE)
    assert train.ids == ["2017-06-01_grasp.h5", "mug.h5/0"]
    assert train.groups == ["2017-06-01_grasp", "mug"]
    assert train.visual is not None
    assert train.visual.shape == (2, *SIZE, 3)
    assert train.tactile.shape == (2, *SIZE, 6)
    assert train.tactile_channels == 6
    assert train.label_names == {"grasp": ["success", "failure"]}
    assert train.labels["grasp"].tolist() == [0, 1]  # is_gripping true -> success (0)
    # jaw A in channels 0-2, jaw B in 3-5, both as RGB, whichever way the file stores them
    want_a = cv2.resize(rgb(gelsight_frames[1]), SIZE[::-1], interpolation=cv2.INTER_AREA)
    want_b = cv2.resize(rgb(gelsight_frames[2]), SIZE[::-1], interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(train.tactile[0, ..., :3], want_a)
    np.testing.assert_array_equal(train.tactile[0, ..., 3:], want_b)
    one = load_set(tmp_path, "train", SIZE, tactile_sensors=1)  # the paper's linear-probe input
    np.testing.assert_array_equal(one.tactile, train.tactile[..., :3])
    test = load_set(tmp_path, "test", SIZE)
    assert test.ids == ["mug.h5/1"]
    assert test.labels["grasp"].tolist() == [0]


def test_calandra_loader_without_split_files_uses_a_stable_80_20_split(
    tmp_path: Path, gelsight_frames: np.ndarray, camera_jpeg: bytes
) -> None:
    calandra_tree(tmp_path, gelsight_frames, camera_jpeg)
    for name in ("train.txt", "test.txt"):
        (tmp_path / name).unlink()
    everything = ["2017-06-01_grasp.h5", "mug.h5/0", "mug.h5/1"]
    want_test = [i for i in everything if held_out(i)]
    assert load_set(tmp_path, "train", SIZE).ids == [i for i in everything if i not in want_test]
    if want_test:
        assert load_set(tmp_path, "test", SIZE).ids == want_test
    # the hash is stable: about a fifth of many ids land in test
    assert 0.15 < np.mean([held_out(f"grasp{k}.h5") for k in range(2000)]) < 0.25


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda g: g.__delitem__("gelsightB_during"), "mug.h5/0: 'gelsightB_during' is missing"),
        (
            lambda g: (
                g.__delitem__("gelsightA_during"),
                g.__setitem__("gelsightA_during", np.zeros((4, 4), np.float32)),
            ),
            "mug.h5/0: 'gelsightA_during' is float32 (4, 4)",
        ),
        (
            lambda g: (
                g.__delitem__("gelsightA_during"),
                g.__setitem__("gelsightA_during", np.arange(64, dtype=np.uint8)),
            ),
            "mug.h5/0/gelsightA_during: not a readable image",
        ),
        (lambda g: (g.__delitem__("is_gripping"), g.__setitem__("is_gripping", np.int8(3))), "'is_gripping' is 3"),
    ],
)
def test_calandra_loader_names_the_file_and_the_fault(
    tmp_path: Path, gelsight_frames: np.ndarray, camera_jpeg: bytes, damage, message: str
) -> None:  # type: ignore[no-untyped-def]
    calandra_tree(tmp_path, gelsight_frames, camera_jpeg)
    with h5py.File(tmp_path / "mug.h5", "a") as f:
        damage(f["0"])
    with pytest.raises(DataError, match=message.replace("(", r"\(").replace(")", r"\)")):
        load_set(tmp_path, "train", SIZE)


def test_calandra_loader_refuses_unknown_files(tmp_path: Path, gelsight_frames: np.ndarray, camera_jpeg: bytes) -> None:
    calandra_tree(tmp_path, gelsight_frames, camera_jpeg)
    (tmp_path / "notes.h5").write_bytes(b"not hdf5 at all")
    with pytest.raises(DataError, match="notes.h5: not a readable HDF5 file"):
        load_set(tmp_path, "train", SIZE)
    (tmp_path / "notes.h5").unlink()
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f["something"] = np.zeros(3)
    with pytest.raises(DataError, match="other.h5: no grasp found"):
        load_set(tmp_path, "train", SIZE)
    (tmp_path / "other.h5").unlink()
    (tmp_path / "train.txt").write_text("mug.h5/7\n")
    with pytest.raises(DataError, match=r"train.txt: 1 ids not found .* mug.h5/7"):
        load_set(tmp_path, "train", SIZE)


# -- ObjectFolder Real ------------------------------------------------------------------------
def objectfolder_tree(root: Path, frames: np.ndarray, camera: bytes) -> None:
    for obj in ("1", "12"):
        for trial in range(4):
            touch = root / obj / "tactile_data" / str(trial) / "0"
            (touch / "gelsight").mkdir(parents=True)
            (touch / "cam").mkdir()
            for k in range(2):
                (touch / "gelsight" / f"{k:04d}.png").write_bytes(encode(frames[1 + trial + k], ".png"))
                (touch / "cam" / f"{k:04d}.png").write_bytes(camera)


def test_objectfolder_loader_uses_the_object_as_the_class(
    tmp_path: Path, gelsight_frames: np.ndarray, camera_jpeg: bytes
) -> None:
    objectfolder_tree(tmp_path, gelsight_frames, camera_jpeg)
    assert detect(tmp_path) == "objectfolder"
    sets = [load_set(tmp_path, split, SIZE) for split in ("train", "test")]
    assert sorted(i for s in sets for i in s.ids) == sorted(
        f"{o}/{t}/{k:04d}.png" for o in ("1", "12") for t in range(4) for k in range(2)
    )
    for s in sets:
        assert s.label_names == {"object": ["1", "12"]}
        assert s.tactile.shape[1:] == (*SIZE, 3)
        assert s.visual is not None
        assert [s.label_names["object"][c] for c in s.labels["object"]] == [i.split("/")[0] for i in s.ids]
        assert not set(s.groups) & set(sets[1 - sets.index(s)].groups)  # a trial is in one split


def test_objectfolder_loader_names_a_trial_without_camera_frames(
    tmp_path: Path, gelsight_frames: np.ndarray, camera_jpeg: bytes
) -> None:
    objectfolder_tree(tmp_path, gelsight_frames, camera_jpeg)
    (tmp_path / "12" / "tactile_data" / "2" / "0" / "cam" / "0001.png").unlink()
    with pytest.raises(DataError, match=r"12/tactile_data/2/0/cam: 1 camera frames for 2 GelSight frames"):
        load_set(tmp_path, "train", SIZE)
    (tmp_path / "1" / "tactile_data" / "0" / "0" / "gelsight" / "0000.png").write_bytes(b"\x89PNG\r\n\x1a\nbroken")
    with pytest.raises(DataError, match=r"1/tactile_data/0/0/gelsight/0000.png: not a readable image"):
        load_set(tmp_path, "train", SIZE)


# -- YCB-Slide (DIGIT) ------------------------------------------------------------------------
def ycb_tree(root: Path, frames: np.ndarray) -> None:
    for obj in ("004_sugar_box", "035_power_drill"):
        for run in (0, 4):
            folder = root / "real" / obj / f"dataset_{run}"
            (folder / "frames").mkdir(parents=True)
            np.save(folder / "synced_data.npy", np.zeros((3, 7), np.float32))
            for k in range(3):
                (folder / "frames" / f"frame_{k:07d}.jpg").write_bytes(encode(frames[2 + k + run], ".jpg"))


def test_ycb_slide_loader_splits_by_run_and_has_no_camera(tmp_path: Path, gelsight_frames: np.ndarray) -> None:
    ycb_tree(tmp_path, gelsight_frames)
    assert detect(tmp_path) == "ycb_slide"
    train, test = load_set(tmp_path, "train", SIZE), load_set(tmp_path, "test", SIZE)
    assert len(train) == len(test) == 6
    assert all("/dataset_4/" in i for i in test.ids)
    assert all("/dataset_0/" in i for i in train.ids)
    assert train.label_names == {"object": ["004_sugar_box", "035_power_drill"]}
    assert train.visual is None
    assert train.visual_or_blank().shape == (6, *SIZE, 3)
    with pytest.raises(DataError, match="one tactile sensor"):
        load_set(tmp_path, "train", SIZE, tactile_sensors=2)


def test_ycb_slide_loader_names_a_bad_synced_file(tmp_path: Path, gelsight_frames: np.ndarray) -> None:
    ycb_tree(tmp_path, gelsight_frames)
    bad = tmp_path / "real" / "035_power_drill" / "dataset_4" / "synced_data.npy"
    bad.write_bytes(b"poses as text")
    with pytest.raises(DataError, match="035_power_drill/dataset_4/synced_data.npy: not an .npy file"):
        load_set(tmp_path, "train", SIZE)
    bad.unlink()
    with pytest.raises(DataError, match="dataset_4/synced_data.npy: missing"):
        load_set(tmp_path, "test", SIZE)


def test_an_unknown_layout_is_named(tmp_path: Path) -> None:
    (tmp_path / "readme.txt").write_text("hello")
    with pytest.raises(DataError, match="no known layout"):
        load_set(tmp_path, "train", SIZE)


# -- the synthetic grasp set ------------------------------------------------------------------
def test_grasp_physics() -> None:
    # 100 g held at the centre by 1 N per jaw with mu 0.6: 0.98 N <= 1.2 N
    assert holds(0.1, 0.6, 1.0, offset_mm=0.0, patch_mm=3.0)
    # the same grasp 10 mm off-centre: the torque term (1 + 1.5 * 10 / 3 = 6) sinks it
    assert not holds(0.1, 0.6, 1.0, offset_mm=10.0, patch_mm=3.0)
    # squeezing 6x harder saves it
    assert holds(0.1, 0.6, 6.0, offset_mm=10.0, patch_mm=3.0)


def test_synthetic_grasps_are_in_the_calandra_layout(grasp_dir: Path) -> None:
    assert detect(grasp_dir) == "calandra"
    rows = {r["id"]: r for r in map(json.loads, (grasp_dir / "grasps.jsonl").read_text().splitlines())}
    design = json.loads((grasp_dir / "design.json").read_text())
    assert set(design["sense_only_accuracy"]) >= {"vision_only", "touch_only", "vision_and_touch"}
    for split in ("train", "test"):
        data = load_set(grasp_dir, split, SIZE)
        assert data.tactile.shape[1:] == (*SIZE, 6)
        assert [0 if rows[i]["success"] else 1 for i in data.ids] == data.labels["grasp"].tolist()
        for i in data.ids:
            r = rows[i]
            assert r["success"] == holds(r["mass_kg"], r["friction"], r["force_n"], r["offset_mm"], r["patch_mm"])
    with h5py.File(next(grasp_dir.glob("*.h5"))) as f:
        assert set(f["0"]) == {"kinectA_rgb_during", "gelsightA_during", "gelsightB_during", "is_gripping"}
        jaw = cv2.imdecode(f["0"]["gelsightA_during"][()], cv2.IMREAD_COLOR)
        assert jaw.shape == (480, 640, 3)  # the GelSight frame size
