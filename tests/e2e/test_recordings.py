"""`python -m service.client predict-recording` against a real server (the shipped bundle on ONNX
Runtime fp32, so that a pair's answer does not depend on the batch it rode in beyond float rounding)
on recordings written with rosbags' writers (tests/support/recordings.py): a ROS 1 bag, a ROS 2
SQLite bag and a ROS 2 MCAP bag (and that bag's .mcap file alone), a camera and a tactile sensor at
different rates, stamps a few ms off, dropped camera frames, raw (rgb8, bgr8, rgba8, mono8) and
compressed (JPEG, PNG) frames, distractor topics."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from service.client import Pair, VitapesClient
from service.client.cli import main
from service.protocol.answers import PairResult
from tests.helpers import ROOT, ServerProcess, wait_for
from tests.support.recordings import (
    CAMERA,
    COMPRESSED,
    IMAGE,
    TACTILE,
    Plan,
    Sent,
    expected_pairs,
    recording_path,
    write_recording,
)

pytestmark = pytest.mark.timeout(300)  # a server start, and runs of a few seconds each, on a CPU 3x slower
HEADS = ("category", "hardness", "texture")
PLANS = {  # each kind its own rates and image kinds
    "ros1": Plan(camera_type=COMPRESSED, tactile_type=IMAGE, raw_encodings=("rgb8", "bgr8")),
    "ros2-sqlite": Plan(
        camera_hz=30, tactile_hz=20, tactile=20, camera_type=IMAGE, tactile_type=COMPRESSED,
        raw_encodings=("bgr8", "rgba8"), compressed=("png",), gaps=(8, 10),
    ),
    "ros2-mcap": Plan(
        camera_hz=10, tactile_hz=30, tactile=30, camera_type=COMPRESSED, tactile_type=IMAGE,
        raw_encodings=("bgr8", "mono8"), compressed=("jpeg", "png"), gaps=(4,),
    ),
}  # fmt: skip


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory, shipped_bundle: Path) -> Iterator[ServerProcess]:
    tmp = tmp_path_factory.mktemp("recording_server")
    env = {"VITAPES_MODEL_DIR": str(shipped_bundle), "VITAPES_DATA_DIR": str(tmp / "var")}
    env |= {"VITAPES_RUNTIME": "onnxruntime", "VITAPES_PRECISION": "fp32", "VITAPES_WARMUP": "false"}
    proc = ServerProcess({**env, "VITAPES_INTRA_OP_THREADS": "2"}, tmp / "server.log")
    proc.wait_ready()
    yield proc
    proc.stop()


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, list[Sent]]]:
    """Each kind's recording and the camera and tactile messages it holds; "mcap": the ROS 2 MCAP
    bag's storage file alone."""
    folder = tmp_path_factory.mktemp("recordings")
    made = {}
    for kind, plan in PLANS.items():
        path = recording_path(folder, kind)
        made[kind] = (path, write_recording(path, kind, plan))
    path, sent = made["ros2-mcap"]
    made["mcap"] = (next(path.glob("*.mcap")), sent)
    return made


def command(recording: Path, url: str, out: Path, *extra: str) -> list[str]:
    return [
        sys.executable, "-m", "service.client", "predict-recording", str(recording), "--url", url,
        "--camera", CAMERA, "--tactile", TACTILE, "--out", str(out), *extra,
    ]  # fmt: skip


def predict(recording: Path, url: str, out: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(command(recording, url, out, *extra), cwd=ROOT, capture_output=True, text=True, timeout=240)


def expected(sent: list[Sent], slop_ms: float = 50) -> tuple[list[tuple[int, int]], int]:
    """(tactile stamp, camera stamp) of each pair in the tactile frames' order, and how many are skipped."""
    pairs = expected_pairs(sent, slop_ms)
    found = [(t, c.stamp_ns) for t, c in pairs.items() if c is not None]
    return found, sum(c is None for c in pairs.values())


def served(
    url: str, sent: list[Sent], stamps: list[int], slop_ms: float = 50
) -> tuple[list[PairResult], list[list[float]]]:
    """What /predict and /embed answer for the pairs at `stamps`, sent as image files (8 a request)."""
    by_stamp = {s.stamp_ns: s for s in sent if s.topic == TACTILE}
    nearest = expected_pairs(sent, slop_ms)
    pairs = []
    for stamp in stamps:
        camera = nearest[stamp]
        assert camera is not None
        pairs.append(Pair(camera.file(), by_stamp[stamp].file()))
    results: list[PairResult] = []
    embeddings: list[list[float]] = []
    with VitapesClient(url) as client:
        for i in range(0, len(pairs), 8):
            results += client.predict_pairs(pairs[i : i + 8]).results
            embeddings += client.embed_pairs(pairs[i : i + 8]).embeddings
    return results, embeddings


@pytest.mark.parametrize(("kind", "slop_ms"), [("ros1", 50), ("ros2-sqlite", 40), ("ros2-mcap", 50)])
def test_each_kind_of_recording_is_paired_by_stamp_and_answered_as_predict_and_embed_answer(
    recordings: dict[str, tuple[Path, list[Sent]]], server: ServerProcess, tmp_path: Path, kind: str, slop_ms: float
) -> None:
    path, sent = recordings[kind]
    out = tmp_path / "answers.parquet"
    run = predict(path, server.url, out, "--slop-ms", f"{slop_ms:g}")
    assert run.returncode == 0, run.stderr
    pairs, skipped = expected(sent, slop_ms)
    assert 0 < skipped < len(pairs)  # the plan drops camera frames: some tactile frames have none near
    assert f"predicted {len(pairs)} pairs" in run.stdout
    assert f"skipped {skipped}: {skipped} with no camera frame within {slop_ms:g} ms, the nearest" in run.stdout
    assert "tactile frames" in run.stderr  # the progress bar
    table = pq.read_table(out)
    names = ["stamp_ns", "camera_stamp_ns", *(c for h in HEADS for c in (h, f"{h}_score")), "embedding"]
    assert table.schema.names == names
    assert table.schema.field("stamp_ns").type == pa.int64()
    assert table.schema.field("category").type == pa.string()
    assert table.schema.field("category_score").type == pa.float32()
    assert table.schema.field("embedding").type == pa.list_(pa.float32())
    rows = table.to_pylist()
    assert [(r["stamp_ns"], r["camera_stamp_ns"]) for r in rows] == pairs  # the rule, by brute force
    results, embeddings = served(server.url, sent, [t for t, _ in pairs], slop_ms)
    for row, result, embedding in zip(rows, results, embeddings, strict=True):
        for head in HEADS:
            best = result.predictions[head][0]
            assert row[head] == best.label
            assert row[f"{head}_score"] == pytest.approx(best.score, abs=1e-4)
        np.testing.assert_allclose(np.asarray(row["embedding"], np.float32), embedding, atol=1e-4)


def read_mcap(path: Path) -> dict[str, list[tuple[int, Any]]]:
    topics: dict[str, list[tuple[int, Any]]] = {}
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None
        schemas = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        for _, channel, message, ros in reader.iter_decoded_messages():
            topics.setdefault(channel.topic, []).append((message.log_time, ros))
    assert schemas["/vitapes/predictions"] == "std_msgs/msg/String"
    assert schemas["/vitapes/embedding"] == "std_msgs/msg/Float32MultiArray"
    return topics


def test_an_mcap_out_holds_predictions_embeddings_and_the_inputs_and_resumes_without_duplicates(
    recordings: dict[str, tuple[Path, list[Sent]]], server: ServerProcess, tmp_path: Path
) -> None:
    path, sent = recordings["mcap"]  # a bare .mcap file as the recording
    out = tmp_path / "answers.mcap"
    first = predict(path, server.url, out, "--with-inputs", "--limit", "6", "--no-progress")
    assert first.returncode == 0, first.stderr
    assert "holds 6 answers; stopped at --limit: the same command goes on" in first.stdout
    assert len(read_mcap(out)["/vitapes/predictions"]) == 6
    rest = predict(path, server.url, out, "--with-inputs", "--no-progress")
    assert rest.returncode == 0, rest.stderr
    pairs, _ = expected(sent)
    assert f"predicted {len(pairs) - 6} pairs" in rest.stdout
    topics = read_mcap(out)
    answers = [(log, json.loads(msg.data)) for log, msg in topics["/vitapes/predictions"]]
    assert [(a["stamp_ns"], a["camera_stamp_ns"]) for _, a in answers] == pairs  # each once, in order
    assert [log for log, _ in answers] == [t for t, _ in pairs]  # logged at the tactile frame's stamp
    results, embeddings = served(server.url, sent, [t for t, _ in pairs])
    for (_, body), result in zip(answers, results, strict=True):
        assert body["model"]["name"] == "vitapes-tag-synth"
        for head in HEADS:
            assert [p["label"] for p in body["predictions"][head]] == [p.label for p in result.predictions[head]]
            scores = [p.score for p in result.predictions[head]]
            assert [p["score"] for p in body["predictions"][head]] == pytest.approx(scores, abs=1e-4)
        assert [m["id"] for m in body["matches"]] == [m.id for m in result.matches]
    arrays = topics["/vitapes/embedding"]
    assert [log for log, _ in arrays] == [t for t, _ in pairs]
    for (_, array), embedding in zip(arrays, embeddings, strict=True):
        assert array.layout.dim[0].size == len(embedding)
        np.testing.assert_allclose(np.asarray(array.data, np.float32), embedding, atol=1e-4)
    for topic in (CAMERA, TACTILE):  # every input message copied once, at its stamp, as it was
        copies = topics[topic]
        assert [log for log, _ in copies] == sorted(s.stamp_ns for s in sent if s.topic == topic)
    tactile = next(s for s in sent if s.topic == TACTILE)
    first_copy = topics[TACTILE][0][1]
    assert (first_copy.encoding, first_copy.width, first_copy.height) == (tactile.encoding, 320, 240)


def test_ctrl_c_leaves_a_complete_file_and_the_same_command_goes_on(
    recordings: dict[str, tuple[Path, list[Sent]]], server: ServerProcess, tmp_path: Path
) -> None:
    path, sent = recordings["ros1"]
    out = tmp_path / "interrupted.parquet"
    pairs, _ = expected(sent)
    before = httpx.get(f"{server.url}/stats").json()["totals"]["pairs"]
    slow = ("--pairs-per-request", "1", "--concurrency", "1", "--no-progress")
    proc = subprocess.Popen(command(path, server.url, out, *slow), cwd=ROOT, stderr=subprocess.PIPE, text=True)

    def a_few_computed() -> bool:
        return bool(httpx.get(f"{server.url}/stats").json()["totals"]["pairs"] >= before + 3)

    assert wait_for(lambda: a_few_computed() or proc.poll() is not None, 120)
    proc.send_signal(signal.SIGINT)  # Ctrl-C, a few pairs in
    _, stderr = proc.communicate(timeout=60)
    if proc.returncode == 0:
        pytest.skip("the run finished before it could be interrupted")
    assert proc.returncode == 130, stderr
    assert "holds what was computed: the same command goes on" in stderr
    assert "Traceback" not in stderr
    kept = pq.read_table(out).column("stamp_ns").to_pylist()  # a complete Parquet file, now
    assert kept == [t for t, _ in pairs[: len(kept)]]
    assert len(kept) >= 2  # the third pair was sent once the second's answer was in
    assert not out.with_name(out.name + ".parts").exists()
    rest = predict(path, server.url, out, "--no-progress")
    assert rest.returncode == 0, rest.stderr
    assert f"predicted {len(pairs) - len(kept)} pairs" in rest.stdout
    assert pq.read_table(out).column("stamp_ns").to_pylist() == [t for t, _ in pairs]  # no row twice


def test_what_cannot_be_read_exits_2_naming_it_and_writes_no_out(
    server: ServerProcess, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = tmp_path / "depth.bag"
    odd = Sent("/gelsight/depth", 10**9, 10**9, 0, "16UC1")
    write_recording(bag, "ros1", Plan(tactile=4), extra=[(odd.topic, IMAGE, odd)])
    out = tmp_path / "out.parquet"

    def run(recording: Path, *extra: str, tactile: str = TACTILE, to: Path = out) -> str:
        argv = ["predict-recording", str(recording), "--url", server.url, "--camera", CAMERA, "--tactile", tactile]
        assert main([*argv, "--out", str(to), "--no-progress", *extra]) == 2
        return capsys.readouterr().err

    assert "has no topic /nowhere (--tactile); its topics: /gelsight/depth (sensor_msgs/msg/Image)" in run(
        bag, tactile="/nowhere"
    )
    assert "/robot/status (--tactile) holds std_msgs/msg/String" in run(bag, tactile="/robot/status")
    text = tmp_path / "notes.bag"
    text.write_text("not a bag")
    assert f"{text}: not a recording rosbags can read" in run(text)
    (tmp_path / "folder").mkdir()
    assert "a folder without metadata.yaml, not a ROS 2 bag" in run(tmp_path / "folder")
    assert "want an .parquet or an .mcap file" in run(bag, to=tmp_path / "out.csv")
    assert "--with-inputs is for an .mcap --out" in run(bag, "--with-inputs")
    assert not out.exists()
    # an encoding it cannot read, found once the server has been asked: the real process, no traceback
    found = predict(bag, server.url, out, "--camera", CAMERA, "--tactile", odd.topic)
    assert found.returncode == 2, found.stderr
    assert "/gelsight/depth: sensor_msgs/Image encoding '16UC1' is not one predict-recording reads" in found.stderr
    assert "Traceback" not in found.stderr
    assert not out.exists()
