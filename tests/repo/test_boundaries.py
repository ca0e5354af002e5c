"""Architecture rules: the service never imports torch or model_export; the bundle format imports
neither the service nor torch; model_export uses of the service only the engines it times;
openapi.json does not drift."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_service_never_imports_torch_or_model_export() -> None:
    code = (
        "import sys, service.app, service.server, service.__main__; "
        "bad = [m for m in sys.modules if m == 'torch' or m.startswith(('torch.', 'model_export'))]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    result = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=False)
    assert result.returncode == 0, result.stdout + result.stderr
    for path in (ROOT / "service").rglob("*.py"):
        text = path.read_text()
        assert "import torch" not in text, path
        assert "from torch" not in text, path
        # a message may name the `python -m model_export` command; an import may not
        assert not re.search(r"^\s*(from|import)\s+model_export", text, re.M), path


def _imports(folder: Path) -> dict[Path, list[str]]:
    """Each module's imported module names (absolute imports only: the project uses no relative ones)."""
    found = {}
    for path in folder.rglob("*.py"):
        found[path] = re.findall(r"^\s*(?:from\s+([\w.]+)\s+import|import\s+([\w.]+))", path.read_text(), re.M)
    return {p: [a or b for a, b in names] for p, names in found.items()}


def test_the_bundle_format_imports_neither_the_service_nor_torch() -> None:
    for path, names in _imports(ROOT / "vitapes_bundle").items():
        bad = [n for n in names if n.split(".")[0] in ("service", "model_export", "bench", "torch")]
        assert not bad, f"{path}: {bad}"


def test_model_export_uses_of_the_service_only_its_engines() -> None:
    for path, names in _imports(ROOT / "model_export").items():
        bad = [n for n in names if n.split(".")[0] == "service" and not n.startswith("service.engines")]
        assert not bad, f"{path}: {bad}"


def test_the_service_layers_do_not_import_upwards() -> None:
    """serving/, engines/ and gallery/ never import the transports (api/), the app that composes them,
    or a web framework: the core takes typed requests and raises the project's errors, and each
    transport adapts them (HTTP, gRPC, the WebSocket)."""
    for layer in ("serving", "engines", "gallery"):
        for path, names in _imports(ROOT / "service" / layer).items():
            upward = ("service.api", "service.app", "service.server", "fastapi", "starlette", "grpc", "uvicorn")
            bad = [n for n in names if n.split(".")[0] in upward or n.startswith(upward)]
            assert not bad, f"{path}: {bad}"


def test_openapi_json_is_generated_from_the_app() -> None:
    from service.openapi_dump import render

    committed = (ROOT / "openapi.json").read_text()
    assert json.loads(committed) == json.loads(render()), "openapi.json drifted: run `make openapi`"


def test_openapi_documents_every_endpoint_and_both_content_types() -> None:
    spec = json.loads((ROOT / "openapi.json").read_text())
    paths = spec["paths"]
    for path in (
        "/predict",
        "/embed",
        "/references",
        "/references/{ref_id}",
        "/health/live",
        "/health/ready",
        "/stats",
        "/metrics",
        "/model",
        "/v2",
        "/v2/health/live",
        "/v2/health/ready",
        "/v2/models/{name}",
        "/v2/models/{name}/ready",
        "/v2/models/{name}/infer",
    ):
        assert path in paths, path
    body = paths["/predict"]["post"]["requestBody"]["content"]
    assert {"application/json", "multipart/form-data"} <= set(body)
    responses = paths["/predict"]["post"]["responses"]
    assert {"200", "400", "413", "415", "422", "503", "504"} <= set(responses)
    assert "ErrorResponse" in spec["components"]["schemas"]
    assert "PredictRequest" in spec["components"]["schemas"]


def test_the_docs_document_every_setting_and_the_readme_starts_with_the_two_commands() -> None:
    from service.settings import Settings

    deploy = (ROOT / "docs" / "deploy.md").read_text()
    for name in Settings.model_fields:
        assert f"`VITAPES_{name.upper()}`" in deploy, name
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 250, "the README is the front door: the rest goes to docs/"
    for link in re.findall(r"\]\((docs/[\w.]+)\)", readme):
        assert (ROOT / link).is_file(), link
    first_block = readme.split("```")[1]
    assert first_block.strip().splitlines()[0].startswith("make serve")
    assert first_block.strip().splitlines()[1].startswith("make test")
