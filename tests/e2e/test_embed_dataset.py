"""`python -m service.client embed-dataset` and `VitapesClient.embed_dataset` against a real server
(the shipped bundle on ONNX Runtime fp32, so that a pair's embedding does not depend on the batch it
rode in beyond float rounding) on a small synthetic Touch-and-Go data set."""

from __future__ import annotations

import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from service.client import VitapesClient
from service.client.embed_dataset import read_dataset
from tests.helpers import ROOT, ServerProcess, wait_until


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from model_export.synth import generate

    out = tmp_path_factory.mktemp("embed_data")
    # 4 objects of 4 touches, half of them in test.txt: both split files are read
    generate(out, n=16, seed=3, contacts=4, test_fraction=0.5, workers=1, progress=False)
    return out


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory, shipped_bundle: Path) -> Iterator[ServerProcess]:
    tmp = tmp_path_factory.mktemp("embed_server")
    env = {"VITAPES_MODEL_DIR": str(shipped_bundle), "VITAPES_DATA_DIR": str(tmp / "var")}
    env |= {"VITAPES_RUNTIME": "onnxruntime", "VITAPES_PRECISION": "fp32", "VITAPES_WARMUP": "false"}
    proc = ServerProcess({**env, "VITAPES_INTRA_OP_THREADS": "2"}, tmp / "server.log")
    proc.wait_ready()
    yield proc
    proc.stop()


def command(data: Path, url: str, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "service.client", "embed-dataset", str(data), "--url", url, "--out", str(out), *extra]


def embed(data: Path, url: str, out: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(command(data, url, out, *extra), cwd=ROOT, capture_output=True, text=True, timeout=240)


def expected_ids(data: Path) -> list[str]:
    """The split files' entries without their extension, as a reader independent of the command's."""
    entries = [line.split(",")[0] for s in ("train", "test") for line in (data / f"{s}.txt").read_text().splitlines()]
    return [entry.rsplit(".", 1)[0] for entry in entries]


def test_a_run_cut_short_by_limit_is_completed_by_the_next_without_duplicates(
    data_dir: Path, server: ServerProcess, tmp_path: Path
) -> None:
    out = tmp_path / "embeddings.parquet"
    first = embed(data_dir, server.url, out, "--limit", "5")
    assert first.returncode == 0, first.stderr
    assert "holds 5 rows, 11 pairs to go" in first.stdout
    assert pq.read_table(out).num_rows == 5
    second = embed(data_dir, server.url, out)
    assert second.returncode == 0, second.stderr
    assert "embedded 11 pairs" in second.stdout
    assert "holds 16 rows, 0 pairs to go" in second.stdout
    table = pq.read_table(out)
    ids = table.column("id").to_pylist()
    assert ids == expected_ids(data_dir)  # every pair once, in the split files' order
    schema = table.schema
    assert schema.names == ["id", "embedding", "category", "category_score"]
    assert schema.field("id").type == pa.string()
    assert schema.field("category").type == pa.string()
    assert pa.types.is_list(schema.field("embedding").type)
    assert schema.field("embedding").type.value_type == pa.float32()
    assert schema.field("category_score").type == pa.float32()
    assert schema.metadata[b"vitapes.model"] == b"vitapes-tag-synth"
    assert not out.with_name(out.name + ".parts").exists()
    again = embed(data_dir, server.url, out)  # nothing left to do: the file stays as it is
    assert again.returncode == 0
    assert "embedded 0 pairs" in again.stdout
    assert pq.read_table(out).column("id").to_pylist() == ids


def test_the_rows_are_what_embed_and_predict_answer_for_each_pair(
    data_dir: Path, server: ServerProcess, tmp_path: Path
) -> None:
    out = tmp_path / "typed.parquet"
    with VitapesClient(server.url) as client:
        summary = client.embed_dataset(data_dir, out, pairs_per_request=3, concurrency=2)
        assert (summary.rows, summary.embedded, summary.remaining) == (16, 16, 0)
        table = pq.read_table(out).to_pylist()
        pairs = {p.id: p for p in read_dataset(data_dir).pairs}
        for row in table[::5]:
            pair = pairs[row["id"]]
            alone = np.asarray(client.embed(pair.visual, pair.tactile).embeddings[0], np.float32)
            np.testing.assert_allclose(np.asarray(row["embedding"], np.float32), alone, atol=1e-4)
            best = client.predict(pair.visual, pair.tactile, top_k=1).results[0].predictions["category"][0]
            assert row["category"] == best.label
            assert row["category_score"] == pytest.approx(best.score, abs=1e-4)


def test_register_puts_the_rows_in_the_gallery_once(data_dir: Path, server: ServerProcess, tmp_path: Path) -> None:
    out = tmp_path / "gallery.parquet"
    run = embed(data_dir, server.url, out, "--register", "--no-progress")
    assert run.returncode == 0, run.stderr
    assert "16 references registered" in run.stdout
    with VitapesClient(server.url) as client:
        listed = {item.id: item.label for item in client.references().items if item.source == "runtime"}
        labels = {p.id: p.label for p in read_dataset(data_dir).pairs}
        assert listed == labels  # under the row's id and its category's name from category_reference.txt
        pair = read_dataset(data_dir).pairs[0]
        assert client.predict(pair.visual, pair.tactile, matches=1).results[0].matches[0].id == pair.id
    rerun = embed(data_dir, server.url, out, "--register", "--no-progress")
    assert rerun.returncode == 0, rerun.stderr  # no 409 for the ids already there
    assert "0 references registered" in rerun.stdout


def test_an_interrupted_run_keeps_its_rows_and_the_next_one_goes_on(
    data_dir: Path, server: ServerProcess, tmp_path: Path
) -> None:
    out = tmp_path / "interrupted.parquet"
    before = httpx.get(f"{server.url}/stats").json()["totals"]["pairs"]
    slow = ("--pairs-per-request", "1", "--concurrency", "1", "--no-progress")
    proc = subprocess.Popen(command(data_dir, server.url, out, *slow), cwd=ROOT, stderr=subprocess.PIPE, text=True)
    wait_until(
        lambda: httpx.get(f"{server.url}/stats").json()["totals"]["pairs"] >= before + 3,
        timeout=120,
        what="the run to embed three pairs",
        interval=0.02,
    )
    proc.send_signal(signal.SIGINT)  # Ctrl-C, a few pairs in
    _, stderr = proc.communicate(timeout=60)
    if proc.returncode == 0:
        pytest.skip("the run finished before it could be interrupted")
    assert proc.returncode == 130, stderr
    assert "the same command goes on" in stderr
    kept = pq.read_table(next(out.with_name(out.name + ".parts").glob("part-*.parquet"))).num_rows
    assert kept >= 3
    rest = embed(data_dir, server.url, out, "--no-progress")
    assert rest.returncode == 0, rest.stderr
    assert f"embedded {16 - kept} pairs" in rest.stdout
    assert pq.read_table(out).column("id").to_pylist() == expected_ids(data_dir)


def test_a_folder_that_is_no_known_layout_exits_2_saying_what_was_expected(
    server: ServerProcess, tmp_path: Path
) -> None:
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "photo.jpg").write_bytes(b"\xff\xd8")
    run = embed(tmp_path / "data", server.url, tmp_path / "x.parquet")
    assert run.returncode == 2
    assert "not a known data set layout" in run.stderr
    assert "category_reference.txt" in run.stderr
    assert "train.txt" in run.stderr
    assert "video_frame" in run.stderr
    assert "gelsight_frame" in run.stderr
    assert not (tmp_path / "x.parquet").exists()
