"""The project as it is installed: its console scripts resolve and answer --help, its wheel carries
what the source tree alone does not show (the committed gRPC messages, the page's static files, the
licence), and the client imports none of the server, so that client/pyproject.toml's light
distribution (httpx and pydantic only) works. tests/e2e/test_light_client.py installs that one."""

from __future__ import annotations

import email.parser
import re
import subprocess
import sys
import tomllib
import zipfile
from importlib.metadata import entry_points
from pathlib import Path

import pytest

from tests.helpers import ROOT
from tests.support.wheels import build_wheel

PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
CLIENT = tomllib.loads((ROOT / "client" / "pyproject.toml").read_text())
SCRIPTS = PYPROJECT["project"]["scripts"]
# What `import service.client` must not load: the server's web stack, its engines, image decoding,
# gRPC, and everything of the service and the bundle format but the client and the answers it parses.
SERVER_ONLY = (
    "fastapi",
    "starlette",
    "uvicorn",
    "onnxruntime",
    "openvino",
    "cv2",
    "numpy",
    "PIL",
    "grpc",
    "google.protobuf",
    "prometheus_client",
    "opentelemetry",
    "websockets",  # optional: stream() imports it
    "vitapes_bundle",
)


def test_the_installed_console_scripts_are_the_ones_pyproject_declares() -> None:
    installed = {
        ep.name: ep for ep in entry_points(group="console_scripts") if ep.dist and ep.dist.name == "vitapes-serving"
    }
    assert {name: ep.value for name, ep in installed.items()} == SCRIPTS, (
        "the installed entry points differ from pyproject.toml's [project.scripts]: run `make setup`"
    )
    for name, ep in installed.items():
        assert callable(ep.load()), f"{name} -> {ep.value} is not callable"


def test_every_console_script_answers_help() -> None:
    """Each script, as installed beside this python, prints its usage and exits 0 (run side by side)."""
    bin_dir = Path(sys.executable).parent
    runs = {
        name: subprocess.Popen([bin_dir / name, "--help"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for name in SCRIPTS
    }
    for name, proc in runs.items():
        out, err = proc.communicate(timeout=120)
        assert proc.returncode == 0, f"{name} --help exited {proc.returncode}: {err[-2000:]}"
        assert out.startswith("usage:"), f"{name} --help: {out[:300]}"


def test_importing_the_client_loads_none_of_the_server() -> None:
    code = (
        "import sys, service.client\n"
        f"bad = sorted(m for m in sys.modules if m.startswith({SERVER_ONLY!r}))\n"
        "ours = sorted(m for m in sys.modules if m.startswith('service.')"
        " and not m.startswith(('service.client', 'service.protocol')))\n"
        "print(bad, ours)\n"
        "sys.exit(1 if bad or ours else 0)"
    )
    result = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, (
        f"`import service.client` loaded (third-party, service.*): {result.stdout}{result.stderr}"
    )


def test_the_protocol_imports_pydantic_alone() -> None:
    """service/protocol/ is what the client shares with the server: pydantic and the standard library only."""
    for path in (ROOT / "service" / "protocol").rglob("*.py"):
        names = re.findall(r"^\s*(?:from\s+([\w.]+)\s+import|import\s+([\w.]+))", path.read_text(), re.M)
        bad = {a or b for a, b in names} - {"__future__", "typing", "pydantic"}
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


def test_the_client_distribution_agrees_with_the_project() -> None:
    """client/pyproject.toml: the same version, the same ranges of the packages it shares with
    vitapes-serving, the same script, and only the client's packages."""
    client, project = CLIENT["project"], PYPROJECT["project"]
    assert client["version"] == project["version"]
    server_deps = set(project["dependencies"])
    assert set(client["dependencies"]) <= server_deps, "client/pyproject.toml's ranges differ from pyproject.toml's"
    assert set(client["optional-dependencies"]["stream"]) <= server_deps
    # predict-recording's libraries: the same extra in both, and in the dev environment the tests run in
    recordings = project["optional-dependencies"]["recordings"]
    assert client["optional-dependencies"]["recordings"] == recordings
    assert set(recordings) <= set(project["optional-dependencies"]["dev"])
    assert client["scripts"] == {"vitapes-client": SCRIPTS["vitapes-client"]}
    assert sorted(CLIENT["tool"]["setuptools"]["packages"]) == [
        "service.client",
        "service.client.recordings",
        "service.protocol",
    ]
    assert (ROOT / "client" / "LICENSE").read_bytes() == (ROOT / "LICENSE").read_bytes()


def _metadata(wheel: zipfile.ZipFile, dist: str) -> email.message.Message:
    return email.parser.Parser().parsestr(wheel.read(f"{dist}-0.1.0.dist-info/METADATA").decode())


@pytest.mark.slow
def test_the_wheel_carries_the_stubs_the_static_files_and_the_licence(tmp_path: Path) -> None:
    with zipfile.ZipFile(build_wheel("vitapes-serving", tmp_path)) as wheel:
        names = set(wheel.namelist())
        for committed in ("kserve_v2_pb2.py", "kserve_v2_pb2.pyi", "kserve_v2.proto"):
            assert f"service/api/proto/{committed}" in names, committed
        static = {p.relative_to(ROOT).as_posix() for p in (ROOT / "service" / "web" / "static").iterdir()}
        assert static, "service/web/static/ is empty"
        assert static <= names, sorted(static - names)
        assert "service/protocol/answers.py" in names
        assert "vitapes_serving-0.1.0.dist-info/licenses/LICENSE" in names
        assert not any(n.startswith("tests/") for n in names)
        metadata = _metadata(wheel, "vitapes_serving")
        assert metadata["License-Expression"] == "MIT"
        scripts = wheel.read("vitapes_serving-0.1.0.dist-info/entry_points.txt").decode()
        for name, target in SCRIPTS.items():
            assert f"{name} = {target}" in scripts, name


@pytest.mark.slow
def test_the_client_wheel_holds_the_client_and_the_answers_only(tmp_path: Path) -> None:
    with zipfile.ZipFile(build_wheel("vitapes-client", tmp_path)) as wheel:
        modules = {n for n in wheel.namelist() if not n.startswith("vitapes_client-")}
        assert "service/client/__init__.py" in modules
        assert "service/client/recordings/run.py" in modules  # predict-recording, its libraries in the extra
        assert all(n.startswith(("service/client/", "service/protocol/")) for n in modules), sorted(modules)
        metadata = _metadata(wheel, "vitapes_client")
        assert metadata["License-Expression"] == "MIT"
        assert sorted(metadata.get_all("Requires-Dist") or []) == [
            "httpx>=0.27",
            'mcap-ros2-support>=0.5; extra == "recordings"',
            'mcap>=1.2; extra == "recordings"',
            'pyarrow>=15; extra == "recordings"',
            "pydantic>=2.7",
            'rosbags>=0.10; extra == "recordings"',
            'websockets>=13; extra == "stream"',
        ]  # the recordings extra: predict-recording's libraries, none of them in the light install
