"""predict-recording's files without a server: the images it sends (sensor_msgs decoded to PNG or
passed through), and its two outputs with their shards, resume points and checks."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from service.client.recordings import RecordingError
from service.client.recordings.answers import Answer
from service.client.recordings.images import COMPRESSED, RAW, encoded_image
from service.client.recordings.mcap_out import EMBEDDING, MSGDEFS, PREDICTIONS, RecordingMcap
from service.client.recordings.parquet_out import RecordingParquet
from service.client.recordings.source import Frame
from service.protocol.answers import LabelScore, ModelRef, PairResult
from tests.helpers import ROOT

SETTINGS = {
    "vitapes.model": "vitapes-test",
    "vitapes.version": "1.0.0",
    "vitapes.camera": "/cam",
    "vitapes.tactile": "/touch",
    "vitapes.slop_ms": "50",
    "vitapes.recording": "starts 0 ns, 9 tactile frames",
}
HEADS = ["category", "hardness"]


def _example() -> np.ndarray:
    img = cv2.imread(str(ROOT / "examples" / "synth-glass" / "tactile.png"), cv2.IMREAD_COLOR)
    assert img is not None
    return np.asarray(img)


PIXELS = _example()  # BGR, 320x240


def raw(encoding: str, pixels: np.ndarray, pad: int = 0) -> SimpleNamespace:
    height, width = pixels.shape[:2]
    step = pixels[0].size + pad
    rows = np.zeros((height, step), np.uint8)
    rows[:, : pixels[0].size] = pixels.reshape(height, -1)
    return SimpleNamespace(height=height, width=width, encoding=encoding, step=step, data=rows.reshape(-1))


def decoded(png: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert img is not None
    return np.asarray(img)


@pytest.mark.parametrize(
    ("encoding", "convert"),
    [
        ("rgb8", cv2.COLOR_BGR2RGB),
        ("bgr8", None),
        ("rgba8", cv2.COLOR_BGR2RGBA),
        ("bgra8", cv2.COLOR_BGR2BGRA),
    ],
)
def test_a_raw_color_image_becomes_a_png_of_its_pixels(encoding: str, convert: int | None) -> None:
    pixels = cv2.cvtColor(PIXELS, convert) if convert is not None else PIXELS
    png = encoded_image(RAW, raw(encoding, pixels, pad=3), "/touch")  # padded rows, as some drivers write
    assert png.startswith(b"\x89PNG")
    np.testing.assert_array_equal(decoded(png), PIXELS)  # cv2 reads it back as BGR: the same pixels, alpha gone


def test_a_mono8_image_becomes_a_gray_png() -> None:
    gray = cv2.cvtColor(PIXELS, cv2.COLOR_BGR2GRAY)
    np.testing.assert_array_equal(decoded(encoded_image(RAW, raw("mono8", gray), "/touch")), gray)


def test_a_compressed_jpeg_or_png_goes_as_it_is_and_anything_else_is_named() -> None:
    jpeg = (ROOT / "examples" / "synth-glass" / "visual.jpg").read_bytes()
    assert encoded_image(COMPRESSED, SimpleNamespace(format="jpeg", data=np.frombuffer(jpeg, np.uint8)), "/c") == jpeg
    webp = SimpleNamespace(format="webp", data=b"RIFF\x00\x00\x00\x00WEBP")
    with pytest.raises(RecordingError, match=r"/c: a sensor_msgs/CompressedImage of format 'webp'"):
        encoded_image(COMPRESSED, webp, "/c")


def test_an_encoding_it_cannot_read_and_a_short_image_are_named() -> None:
    with pytest.raises(RecordingError, match=r"/depth: sensor_msgs/Image encoding '16UC1' is not one .* \(rgb8, bgr8"):
        encoded_image(RAW, raw("16UC1", PIXELS[..., :2]), "/depth")
    short = raw("rgb8", PIXELS)
    short.data = short.data[:100]
    with pytest.raises(RecordingError, match=r"/touch: a sensor_msgs/Image of 320x240 rgb8 .* fewer than its size"):
        encoded_image(RAW, short, "/touch")


@pytest.mark.parametrize("msgtype", sorted(MSGDEFS))
def test_the_message_definitions_are_the_ros2_ones(msgtype: str) -> None:
    from rosbags.typesys import Stores, get_typestore

    assert MSGDEFS[msgtype] == get_typestore(Stores.ROS2_HUMBLE).generate_msgdef(msgtype, ros_version=2)[0]


def answer(stamp: int, label: str = "Glass") -> Answer:
    predictions = {h: [LabelScore(label=label, score=0.75), LabelScore(label="x", score=0.25)] for h in HEADS}
    result = PairResult(predictions=predictions, matches=[], embedding=[0.6, 0.8, 0.0])
    return Answer(stamp, stamp - 3, ModelRef(name="vitapes-test", version="1.0.0"), result)


def test_parquet_rows_shards_resume_and_a_merge_cut_short(tmp_path: Path) -> None:
    out = tmp_path / "run.parquet"
    store = RecordingParquet(out, HEADS, SETTINGS)
    assert store.last_stamp() is None
    for stamp in (10, 20):
        store.add_answer(answer(stamp))
    store.flush()
    store.add_answer(answer(30))
    store.flush()
    assert store.last_stamp() == 30
    shards = sorted(store.parts.glob("part-*.parquet"))
    assert len(shards) == 2
    assert store.merge() == 3
    assert not store.parts.exists()
    table = pq.read_table(out)
    assert table.schema.names == [
        "stamp_ns", "camera_stamp_ns", "category", "category_score", "hardness", "hardness_score", "embedding"
    ]  # fmt: skip
    assert table.column("stamp_ns").to_pylist() == [10, 20, 30]
    assert table.column("camera_stamp_ns").to_pylist() == [7, 17, 27]
    assert table.column("category_score").to_pylist() == [0.75] * 3
    assert table.column("embedding").to_pylist()[0] == pytest.approx([0.6, 0.8, 0.0])
    # a later run; one of its shards repeats rows OUT already holds (a merge cut before removing it)
    again = RecordingParquet(out, HEADS, SETTINGS)
    assert again.last_stamp() == 30
    again.add([(20, 17, "Glass", 0.75, "Glass", 0.75, [0.0] * 3), (30, 27, "Glass", 0.75, "Glass", 0.75, [0.0] * 3)])
    again.flush()
    again.add_answer(answer(40))
    assert again.merge() == 4
    assert pq.read_table(out).column("stamp_ns").to_pylist() == [10, 20, 30, 40]


def test_parquet_of_another_model_or_other_settings_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "run.parquet"
    store = RecordingParquet(out, HEADS, SETTINGS)
    store.add_answer(answer(10))
    store.merge()
    with pytest.raises(RecordingError, match="holds embeddings of vitapes-test 1.0.0, the server serves other 2"):
        RecordingParquet(out, HEADS, {**SETTINGS, "vitapes.model": "other", "vitapes.version": "2"}).last_stamp()
    with pytest.raises(RecordingError, match="was written with slop_ms '50', this run has '20'"):
        RecordingParquet(out, HEADS, {**SETTINGS, "vitapes.slop_ms": "20"}).last_stamp()
    with pytest.raises(RecordingError, match="--with-inputs is for an .mcap"):
        store.add_input(frame("/cam", 1))


def frame(topic: str, stamp: int) -> Frame:
    header = SimpleNamespace(stamp=SimpleNamespace(sec=0, nanosec=stamp), frame_id="f")
    msg = SimpleNamespace(header=header, format="jpeg", data=np.frombuffer(b"\xff\xd8\xff\xe0jpeg", np.uint8))
    return Frame("camera", topic, COMPRESSED, stamp, stamp + 5, msg)


def read_mcap(path: Path) -> tuple[dict[str, list[tuple[int, int, Any]]], dict[str, dict[str, str]]]:
    """{topic: [(log time, publish time, decoded message)]}, {metadata name: record}."""
    topics: dict[str, list[tuple[int, int, Any]]] = {}
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, ros in reader.iter_decoded_messages(log_time_order=False):
            topics.setdefault(channel.topic, []).append((message.log_time, message.publish_time, ros))
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return topics, meta


def test_mcap_answers_and_copies_are_ros2_messages_with_the_run_s_records(tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    store = RecordingMcap(out, SETTINGS)
    store.add_input(frame("/cam", 7))
    store.add_answer(answer(10))
    store.add_input(frame("/cam", 17))
    store.flush()
    store.add_answer(answer(20))
    assert store.merge() == 2
    assert not store.parts.exists()
    topics, meta = read_mcap(out)
    assert [(log, publish) for log, publish, _ in topics[PREDICTIONS]] == [(10, 10), (20, 20)]
    body = json.loads(topics[PREDICTIONS][0][2].data)
    assert body["stamp_ns"] == 10
    assert body["camera_stamp_ns"] == 7
    assert body["model"] == {"name": "vitapes-test", "version": "1.0.0"}
    assert body["predictions"]["category"][0] == {"label": "Glass", "score": 0.75}
    assert "embedding" not in body
    embedding = topics[EMBEDDING][1][2]
    assert list(embedding.data) == pytest.approx([0.6, 0.8, 0.0])
    assert embedding.layout.dim[0].label == "embedding"
    assert embedding.layout.dim[0].size == 3
    copies = topics["/cam"]
    assert [(log, publish) for log, publish, _ in copies] == [(7, 12), (17, 22)]  # at the stamp; recorded time
    assert copies[0][2].format == "jpeg"
    assert copies[0][2].header.frame_id == "f"
    assert meta["vitapes"] == SETTINGS
    assert meta["vitapes.progress"]["answers"] == "2"
    assert meta["vitapes.progress"]["copied:/cam"] == "2"
    # resuming: the last answer's stamp and the copies made, from the records alone
    again = RecordingMcap(out, SETTINGS)
    assert (again.last_stamp(), again.copied("/cam"), again.copied("/touch")) == (20, 2, 0)


def test_a_merge_cut_before_its_shards_were_removed_is_finished_by_the_next_run(tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    store = RecordingMcap(out, SETTINGS)
    store.add_answer(answer(10))
    store.flush()
    shard = next(store.parts.glob("part-*.mcap"))
    kept = shard.read_bytes()
    store.merge()
    store.parts.mkdir()
    shard.write_bytes(kept)  # as if the process died between replacing OUT and removing the shard
    again = RecordingMcap(out, SETTINGS)
    assert not shard.exists()
    assert again.last_stamp() == 10
    again.add_answer(answer(20))
    assert again.merge() == 2
    assert [log for log, _, _ in read_mcap(out)[0][PREDICTIONS]] == [10, 20]


def test_an_mcap_of_another_model_or_not_of_this_command_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    store = RecordingMcap(out, SETTINGS)
    store.add_answer(answer(10))
    store.merge()
    with pytest.raises(RecordingError, match="holds embeddings of vitapes-test 1.0.0, the server serves other 1.0.0"):
        RecordingMcap(out, {**SETTINGS, "vitapes.model": "other"})
    with pytest.raises(RecordingError, match="was written with camera '/cam', this run has '/left'"):
        RecordingMcap(out, {**SETTINGS, "vitapes.camera": "/left"})
    out.write_bytes(b"not an mcap file")
    with pytest.raises(RecordingError, match="not an MCAP file predict-recording can resume"):
        RecordingMcap(out, SETTINGS)


def test_the_command_line_loads_the_recordings_libraries_only_for_the_verb() -> None:
    code = (
        "import sys, service.client, service.client.cli\n"
        "print(sorted(m for m in ('rosbags', 'mcap', 'mcap_ros2', 'numpy', 'pyarrow') if m in sys.modules))"
    )
    found = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert found.stdout.strip() == "[]"


def test_without_the_recordings_extra_the_verb_says_how_to_get_it(tmp_path: Path) -> None:
    """The light client without rosbags (`import rosbags` raising ImportError): exit 2, no traceback."""
    argv = ["predict-recording", str(tmp_path / "x.bag"), "--camera", "/c", "--tactile", "/t", "--out", "o.parquet"]
    code = f"import sys; sys.modules['rosbags'] = None\nfrom service.client.cli import main\nsys.exit(main({argv!r}))"
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert run.returncode == 2, run.stderr
    assert "pip install 'vitapes-client[recordings]'" in run.stderr
    assert "Traceback" not in run.stderr
