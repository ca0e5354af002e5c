"""The runtime-only install (`make setup-runtime`, what `make serve` and the container get): no torch,
and every runtime and precision of the shipped bundle answers /predict through a real uvicorn process."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

from service.client import VitapesClient
from service.engines import choose
from service.settings import Settings
from tests.helpers import ROOT, ServerProcess
from vitapes_bundle.bundle import load_bundle

# the first test pays runtime_python's `make setup-runtime` (its own limit 900 s), then servers of every combination
pytestmark = [pytest.mark.slow, pytest.mark.timeout(1800)]

COMBINATIONS = [
    ("onnxruntime", "fp32"),
    ("onnxruntime", "int8"),
    ("openvino", "fp32"),
    ("openvino", "bf16"),
    ("openvino", "int8"),
]


@pytest.fixture(scope="module")
def runtime_python(tmp_path_factory: pytest.TempPathFactory) -> Path:
    venv = tmp_path_factory.mktemp("runtime") / "venv"
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH")}
    subprocess.run(["make", "-s", "setup-runtime", f"VENV={venv}"], cwd=ROOT, env=env, check=True, timeout=900)
    return venv / "bin" / "python"


def start(runtime_python: Path, shipped_bundle: Path, tmp: Path, **env: str) -> ServerProcess:
    full = {
        "VITAPES_MODEL_DIR": str(shipped_bundle),
        "VITAPES_DATA_DIR": str(tmp / "var"),
        "VITAPES_INTRA_OP_THREADS": "2",
        "VITAPES_MAX_BATCH_SIZE": "4",
        "VITAPES_MAX_PAIRS_PER_REQUEST": "4",
        **env,
    }
    server = ServerProcess(full, tmp / f"server-{'-'.join(env.values()) or 'auto'}.log", python=str(runtime_python))
    server.wait_ready(timeout=180)
    return server


def predict(server: ServerProcess, pair: tuple[bytes, bytes]) -> str:
    """The top category label of the pair."""
    with VitapesClient(server.url) as client:
        return client.predict(*pair, include_embedding=True).results[0].predictions["category"][0].label


def test_the_runtime_install_has_no_torch(runtime_python: Path) -> None:
    probe = subprocess.run([str(runtime_python), "-c", "import torch"], capture_output=True, text=True)
    assert probe.returncode != 0
    assert "No module named 'torch'" in probe.stderr


def test_the_client_and_the_page_need_only_the_runtime(runtime_python: Path) -> None:
    code = (
        "import service.client, service.web; from fastapi_offline import FastAPIOffline; "
        "assert (service.web.STATIC / 'app.js').is_file()"
    )
    probe = subprocess.run([str(runtime_python), "-c", code], capture_output=True, text=True, check=False)
    assert probe.returncode == 0, probe.stderr


def test_every_runtime_and_precision_answers_without_torch(
    runtime_python: Path, shipped_bundle: Path, real_pair: tuple[bytes, bytes], tmp_path: Path
) -> None:
    answers = {}
    for runtime, precision in COMBINATIONS:
        server = start(runtime_python, shipped_bundle, tmp_path, VITAPES_RUNTIME=runtime, VITAPES_PRECISION=precision)
        try:
            with VitapesClient(server.url) as client:
                engine = client.model()["engine"]
            assert (engine["runtime"], engine["precision"]) == (runtime, precision)
            answers[(runtime, precision)] = predict(server, real_pair)
        finally:
            assert server.stop() == 0
    reference = answers[("onnxruntime", "fp32")]
    for key, label in answers.items():
        assert label == reference, key


def test_auto_and_the_precision_setting_alone(
    runtime_python: Path, shipped_bundle: Path, real_pair: tuple[bytes, bytes], tmp_path: Path
) -> None:
    expected = choose(Settings(model_dir=shipped_bundle), load_bundle(shipped_bundle))
    for env, want in (({}, (expected.runtime, expected.precision)), ({"VITAPES_PRECISION": "int8"}, None)):
        server = start(runtime_python, shipped_bundle, tmp_path, **env)
        try:
            with VitapesClient(server.url) as client:
                engine, stats_engine = client.model()["engine"], client.stats()["engine"]
            assert engine["reason"]
            assert stats_engine["reason"] == engine["reason"]
            if want is not None:
                assert (engine["runtime"], engine["precision"]) == want
                assert engine["verified"] is True
            else:
                assert engine["precision"] == "int8"
            predict(server, real_pair)
        finally:
            assert server.stop() == 0
