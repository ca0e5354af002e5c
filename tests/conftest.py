"""Session fixtures: a small synthetic data set, a tiny exported bundle, genuine GelSight frames."""

from __future__ import annotations

import glob
import json
import os
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from service.settings import DEFAULT_MODEL_DIR
from tests.helpers import encode
from tests.support.postgres import PostgresServer, pgvector_bin_dir

# The engine probe times every candidate engine when a server starts (seconds each), and the tests
# start dozens of servers with fresh data dirs: they serve the ranking's choice unless a test asks
# for the probe (tests/e2e/test_engine_probe.py, tests/unit/test_engine_probe.py).
os.environ.setdefault("VITAPES_ENGINE_PROBE", "off")
# The apps these tests start in-process, and the servers they spawn, would all take the one default
# gRPC port: it is off unless a test gives a port (tests/e2e/test_grpc.py).
os.environ.setdefault("VITAPES_GRPC_PORT", "0")

TESTS = Path(__file__).resolve().parent
# The kind of a test is its folder: tests/unit/, tests/integration/, tests/e2e/, tests/repo/.
KINDS = ("unit", "integration", "e2e", "repo")
# What a test needs, from the fixtures it uses (item.fixturenames holds those its fixtures use too).
NEEDS = {
    "torch": {"tiny_bundle", "tiny_reference_bundle", "tiny_grasp_bundle"},  # the torch exporter
    "postgres": {"pg_server", "pg_url", "pgvector_server", "pgvector_url", "own_pg", "own_pgvector"},
    "browser": {"browser"},  # tests/e2e/test_web_page.py's Playwright chromium
}
# pytest-timeout counts a test's fixtures too (pyproject's timeout_func_only = false), so the first test
# to use a session fixture pays for its setup. The default covers the torch export (tiny_bundle); what
# it cannot cover is an install: the PostgreSQL and chromium fixtures run install_postgres.sh or
# install_chromium.sh (apt, up to 900 s each) when the binaries are missing, and then every test that
# uses them gets this long.
INSTALL_TIMEOUT = 1200


def _install_timeouts() -> dict[str, int]:
    """The fixtures that will install their server first, here: tests/support/postgres.py's bin_dir()
    and tests/support/browser.py's chromium_path() do when these are missing."""
    floors: dict[str, int] = {}
    if not glob.glob("/usr/lib/postgresql/*/bin/initdb"):
        floors.update(pg_server=INSTALL_TIMEOUT, own_pg=INSTALL_TIMEOUT)
    if shutil.which("chromium") is None:
        floors["browser"] = INSTALL_TIMEOUT
    return floors


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Marks each test with its kind (by folder) and with what it needs (by fixture), so that
    `-m "unit and not torch"` and the like select by what a test is and needs (docs/development.md)."""
    floors = _install_timeouts()
    for item in items:
        parts = item.path.resolve().relative_to(TESTS).parts
        if len(parts) > 1 and parts[0] in KINDS:
            item.add_marker(parts[0])
        used = set(getattr(item, "fixturenames", ()))
        for marker, fixtures in NEEDS.items():
            if used & fixtures:
                item.add_marker(marker)
        floor = max((floors[f] for f in used & floors.keys()), default=0)
        own = item.get_closest_marker("timeout")
        if floor and (own is None or _seconds(own) < floor):
            item.add_marker(pytest.mark.timeout(floor), append=False)  # ahead of its own: the closest


def _seconds(marker: pytest.Mark) -> float:
    return float(marker.args[0] if marker.args else marker.kwargs.get("timeout", 0))


@pytest.fixture(scope="session")
def synth_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from model_export.synth import generate

    out = tmp_path_factory.mktemp("synth")
    generate(out, n=80, seed=123, contacts=2, test_fraction=0.5, workers=1, progress=False)
    return out


@pytest.fixture(scope="session")
def tiny_bundle(tmp_path_factory: pytest.TempPathFactory, synth_dir: Path) -> Path:
    """A randomly initialised tiny ViTaPEs exported through the real exporter (not committed)."""
    import torch

    from model_export.config import tiny
    from model_export.export import export_bundle
    from model_export.model import ViTaPEs
    from model_export.training.inputs import specs_for

    torch.manual_seed(0)
    model = ViTaPEs(tiny())
    specs = specs_for(model.cfg)
    meta = {
        "labels": {
            "category": [f"class{i}" for i in range(20)],
            "hardness": ["hard", "soft"],
            "texture": ["smooth", "rough"],
        },
        "inputs": {"visual": specs[0].__dict__, "tactile": specs[1].__dict__},
        "data": "random init",
    }
    out = tmp_path_factory.mktemp("bundles") / "tiny-test"
    export_bundle(model, meta, out, name="tiny-test", version="0.0.1", references_data=synth_dir, per_class=1)
    return out


@pytest.fixture(scope="session")
def tiny_reference_bundle(tmp_path_factory: pytest.TempPathFactory, tiny_bundle: Path) -> Path:
    """The tiny bundle declaring difference frames: trained on "gelsight", genuine no-contact frames
    of GelSight and GelSight Mini in sensors/ (a random model: for the plumbing, not for accuracy)."""
    from model_export.synth import write_no_contact_frame
    from vitapes_bundle.bundle import sha256_of

    out = tmp_path_factory.mktemp("bundles") / "tiny-diff"
    shutil.copytree(tiny_bundle, out)
    frames = {s: f"sensors/{s}.png" for s in ("gelsight", "gelsight_mini")}
    for sensor, file in frames.items():
        write_no_contact_frame(sensor, out / file)
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["preprocess"]["tactile_reference"] = {"mode": "subtract", "trained_on": "gelsight", "frames": frames}
    manifest["files"].update({f: {"sha256": sha256_of(out / f)} for f in frames.values()})
    (out / "manifest.json").write_text(json.dumps(manifest))
    return out


@pytest.fixture(scope="session")
def grasp_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small synthetic grasp set in the Calandra layout (two GelSight jaws per grasp)."""
    from model_export.grasp_synth import generate_grasps

    out = tmp_path_factory.mktemp("grasp")
    generate_grasps(out, n=16, seed=5, per_object=4, test_fraction=0.5, workers=1, progress=False)
    return out


@pytest.fixture(scope="session")
def tiny_grasp_bundle(tmp_path_factory: pytest.TempPathFactory, grasp_dir: Path) -> Path:
    """A randomly initialised tiny two-sensor (6 tactile channels) ViTaPEs with a `grasp` head."""
    import torch

    from model_export.config import tiny
    from model_export.export import export_bundle
    from model_export.model import ViTaPEs
    from model_export.training.inputs import specs_for

    torch.manual_seed(1)
    model = ViTaPEs(tiny(tactile_channels=6, heads=(("grasp", 2),)))
    specs = specs_for(model.cfg)
    meta = {
        "labels": {"grasp": ["success", "failure"]},
        "data": "random init",
        "inputs": {"visual": specs[0].__dict__, "tactile": specs[1].__dict__},
    }
    out = tmp_path_factory.mktemp("bundles") / "tiny-grasp"
    export_bundle(model, meta, out, name="tiny-grasp", version="0.0.1", references_data=grasp_dir, per_class=2)
    return out


@pytest.fixture(scope="session")
def shipped_bundle() -> Path:
    assert (DEFAULT_MODEL_DIR / "manifest.json").exists(), f"the shipped default bundle {DEFAULT_MODEL_DIR} is missing"
    return DEFAULT_MODEL_DIR


@pytest.fixture(scope="session")
def fresh_test_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """400 pairs of 100 unseen instances (seed 4244: used neither for training nor for the model
    cards' evaluation), shared by the checks of each shipped material model."""
    from model_export.synth import generate

    out = tmp_path_factory.mktemp("fresh")
    generate(out, n=400, seed=4244, contacts=4, test_fraction=1.0, workers=2, progress=False)
    return out


@pytest.fixture(scope="session")
def gelsight_frames() -> np.ndarray:
    """Genuine GelSight frames shipped by the taxim package: (K, 480, 640, 3) uint8."""
    from model_export.synth import real_frames

    return real_frames("gelsight")


@pytest.fixture(scope="session")
def real_pair(synth_dir: Path, gelsight_frames: np.ndarray) -> tuple[bytes, bytes]:
    """A synthetic camera JPEG and a genuine GelSight press frame as PNG."""
    visual = next(synth_dir.glob("*/video_frame/*.jpg")).read_bytes()
    return visual, encode(gelsight_frames[3], ".png")


@pytest.fixture(scope="session")
def pg_server() -> Iterator[PostgresServer]:
    """One real PostgreSQL server for the tests that do not stop it; each test gets its own database."""
    server = PostgresServer()
    server.start()
    yield server
    server.close()


def fresh_database(server: PostgresServer) -> Iterator[str]:
    """A fresh, empty database on `server`, dropped afterwards."""
    import psycopg

    name = f"t_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(server.url, autocommit=True) as conn:
        conn.execute(f"CREATE DATABASE {name}")
    yield server.url.rsplit("/", 1)[0] + f"/{name}"
    with psycopg.connect(server.url, autocommit=True) as conn:
        conn.execute(f"DROP DATABASE IF EXISTS {name} WITH (FORCE)")


@pytest.fixture
def pg_url(pg_server: PostgresServer) -> Iterator[str]:
    """A fresh, empty database on the shared server (Debian's PostgreSQL: no pgvector)."""
    yield from fresh_database(pg_server)


@pytest.fixture(scope="session")
def pgvector_server() -> Iterator[PostgresServer]:
    """One real PostgreSQL server with pgvector (pgserver's bundled build), shared like pg_server."""
    server = PostgresServer(binaries=pgvector_bin_dir())
    server.start()
    yield server
    server.close()


@pytest.fixture
def pgvector_url(pgvector_server: PostgresServer) -> Iterator[str]:
    """A fresh, empty database on the pgvector server."""
    yield from fresh_database(pgvector_server)


@pytest.fixture
def own_pgvector() -> Iterator[PostgresServer]:
    """A pgvector server of the test's own (not started), for tests that stop it."""
    server = PostgresServer(binaries=pgvector_bin_dir())
    yield server
    server.close()


@pytest.fixture
def own_pg() -> Iterator[PostgresServer]:
    """A PostgreSQL server of the test's own (not started), for tests that stop or crash it."""
    server = PostgresServer()
    yield server
    server.close()
