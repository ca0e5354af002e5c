"""The runtime-only install (`make setup-runtime`, what `make serve` and the container get): no torch,
and every runtime and precision of the shipped bundle answers /predict through a real uvicorn process."""

from __future__ import annotations

import base64
import os
import subprocess
from pathlib import Path

import httpx
import pytest

from service.bundle import load_bundle
from service.engines import choose
from service.settings import Settings
from tests.helpers import ROOT, ServerProcess

pytestmark = pytest.mark.slow

COMBINATIONS = [("onnxruntime", "fp32"), ("onnxruntime", "int8"), ("openvino", "fp32"), ("openvino", "bf16"),
                ("openvino", "int8")]


@pytest.fixture(scope="module")
def runtime_python(tmp_path_factory: pytest.TempPathFactory) -> Path:
    venv = tmp_path_factory.mktemp("runtime") / "venv"
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH")}
    subprocess.run(["make", "-s", "setup-runtime", f"VENV={venv}"], cwd=ROOT, env=env, check=True, timeout=900)
    return venv / "bin" / "python"


def start(runtime_python: Path, shipped_bundle: Path, tmp: Path, **env: str) -> ServerProcess:
    full = {"VITAPES_MODEL_DIR": str(shipped_bundle), "VITAPES_DATA_DIR": str(tmp / "var"),
            "VITAPES_INTRA_OP_THREADS": "2", "VITAPES_MAX_BATCH_SIZE": "4", "VITAPES_MAX_PAIRS_PER_REQUEST": "4",
            **env}
    server = ServerProcess(full, tmp / f"server-{'-'.join(env.values()) or 'auto'}.log", python=str(runtime_python))
    server.wait_ready(timeout=180)
    return server


def predict(server: ServerProcess, pair: tuple[bytes, bytes]) -> dict[str, object]:
    body = {"pairs": [{"visual": base64.b64encode(pair[0]).decode(), "tactile": base64.b64encode(pair[1]).decode()}],
            "include_embedding": True}
    r = httpx.post(f"{server.url}/predict", json=body, timeout=60)
    assert r.status_code == 200, r.text
    result: dict[str, object] = r.json()["results"][0]
    return result


def test_the_runtime_install_has_no_torch(runtime_python: Path) -> None:
    probe = subprocess.run([str(runtime_python), "-c", "import torch"], capture_output=True, text=True)
    assert probe.returncode != 0
    assert "No module named 'torch'" in probe.stderr


def test_every_runtime_and_precision_answers_without_torch(runtime_python: Path, shipped_bundle: Path,
                                                           real_pair: tuple[bytes, bytes], tmp_path: Path) -> None:
    answers = {}
    for runtime, precision in COMBINATIONS:
        server = start(runtime_python, shipped_bundle, tmp_path, VITAPES_RUNTIME=runtime, VITAPES_PRECISION=precision)
        try:
            engine = httpx.get(f"{server.url}/model", timeout=10).json()["engine"]
            assert (engine["runtime"], engine["precision"]) == (runtime, precision)
            answers[(runtime, precision)] = predict(server, real_pair)
        finally:
            assert server.stop() == 0
    reference = answers[("onnxruntime", "fp32")]["predictions"]["category"][0]["label"]  # type: ignore[index]
    for key, result in answers.items():
        assert result["predictions"]["category"][0]["label"] == reference, key  # type: ignore[index]


def test_auto_and_the_precision_setting_alone(runtime_python: Path, shipped_bundle: Path,
                                              real_pair: tuple[bytes, bytes], tmp_path: Path) -> None:
    expected = choose(Settings(model_dir=shipped_bundle), load_bundle(shipped_bundle))
    for env, want in (({}, (expected.runtime, expected.precision)), ({"VITAPES_PRECISION": "int8"}, None)):
        server = start(runtime_python, shipped_bundle, tmp_path, **env)
        try:
            engine = httpx.get(f"{server.url}/model", timeout=10).json()["engine"]
            stats_engine = httpx.get(f"{server.url}/stats", timeout=10).json()["engine"]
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
