from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import ServerProcess, encode, free_port


@pytest.fixture
def start_server(tmp_path: Path, shipped_bundle: Path) -> Iterator[Callable[..., ServerProcess]]:
    """Start real `python -m service` processes (shipped bundle unless overridden); all stopped after."""
    started: list[ServerProcess] = []

    def start(wait: bool = True, **env: str | None) -> ServerProcess:
        env = {
            "VITAPES_MODEL_DIR": str(shipped_bundle),
            "VITAPES_DATA_DIR": str(tmp_path / "var"),
            "VITAPES_INTRA_OP_THREADS": "2",
            # No warm-up at each batch size (most of a start here, 6-7 s): a test that needs it sets it.
            "VITAPES_WARMUP": "false",
            **env,
        }
        server = ServerProcess(env, tmp_path / f"server{len(started)}.log")
        started.append(server)
        if wait:
            server.wait_ready()
        return server

    yield start
    for server in started:
        server.stop()


@pytest.fixture(scope="module")
def shared_server(tmp_path_factory: pytest.TempPathFactory, shipped_bundle: Path) -> Iterator[ServerProcess]:
    """One server for the read-only e2e checks."""
    tmp = tmp_path_factory.mktemp("e2e")
    server = ServerProcess(
        {
            "VITAPES_MODEL_DIR": str(shipped_bundle),
            "VITAPES_DATA_DIR": str(tmp / "var"),
            "VITAPES_MAX_DELAY_MS": "20",
        },
        tmp / "server.log",
    )
    server.wait_ready()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def fp32_server(tmp_path_factory: pytest.TempPathFactory, shipped_bundle: Path) -> Iterator[ServerProcess]:
    """The reference engine (ONNX Runtime fp32), which an independent client reproduces within
    1e-4; with gRPC on (`grpc_target`)."""
    tmp = tmp_path_factory.mktemp("fp32")
    server = ServerProcess(
        {
            "VITAPES_MODEL_DIR": str(shipped_bundle),
            "VITAPES_DATA_DIR": str(tmp / "var"),
            "VITAPES_RUNTIME": "onnxruntime",
            "VITAPES_PRECISION": "fp32",
            "VITAPES_GRPC_PORT": str(free_port()),
        },
        tmp / "server.log",
    )
    server.wait_ready()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def pairs(synth_dir: Path, gelsight_frames: np.ndarray) -> list[tuple[bytes, bytes]]:
    """Real files: generator JPEGs, and genuine GelSight frames as JPEG and PNG tactile inputs."""
    visuals = sorted(synth_dir.glob("*/video_frame/*.jpg"))[:3]
    tactile = sorted(synth_dir.glob("*/gelsight_frame/*.jpg"))[:1]
    return [
        (visuals[0].read_bytes(), tactile[0].read_bytes()),
        (visuals[1].read_bytes(), encode(gelsight_frames[7], ".png")),
        (visuals[2].read_bytes(), encode(gelsight_frames[0], ".jpg")),
    ]
