"""The documented commands, run as they are written against a real server: the README's curl and
client example, and docs/api.md's API commands (curl, the example pairs)."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from tests.helpers import ROOT, ServerProcess


def api_doc_block() -> str:
    """The first bash block of docs/api.md: every endpoint, one command each."""
    doc = (ROOT / "docs" / "api.md").read_text()
    return doc.split("```bash\n", 1)[1].split("```", 1)[0]


def readme_curl_block() -> str:
    return (ROOT / "README.md").read_text().split("```bash\n", 1)[1].split("```", 1)[0]


@pytest.mark.timeout(600)  # the doc's script is limited to 300 s below, after a server start
def test_every_api_command_of_the_api_doc_succeeds(start_server: Callable[..., ServerProcess], tmp_path: Path) -> None:
    server = start_server(VITAPES_API_KEY="readme-key")  # the gallery commands send $VITAPES_API_KEY
    block = api_doc_block()
    assert "URL=http://127.0.0.1:8000" in block
    assert "examples/" in block
    script = (
        block.replace("URL=http://127.0.0.1:8000", f"URL={server.url}")
        .replace(".venv/bin/python", sys.executable)
        .replace("infer.json", str(tmp_path / "infer.json"))
    )
    # curl -f: an HTTP error status fails the command, and with it the script (set -e).
    prelude = 'set -euo pipefail\ncurl() { command curl -fsS "$@"; echo; }\n'
    result = subprocess.run(
        ["bash", "-c", prelude + script],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
        env={**os.environ, "VITAPES_API_KEY": "readme-key"},
    )
    assert result.returncode == 0, result.stderr[-2000:]
    out = result.stdout
    assert out.count('"predictions"') == 2  # /predict multipart and JSON
    assert '"added":["lab/mug-1"]' in out
    assert '"embeddings"' in out
    assert '"status":"ready"' in out
    assert "vitapes_requests_total" in out
    assert '"model_name": "vitapes-tag-synth"' in out or '"model_name":"vitapes-tag-synth"' in out


def test_the_client_example_of_the_readme_runs(shared_server: ServerProcess) -> None:
    section = (ROOT / "README.md").read_text().split("### The Python client", 1)[1]
    code = section.split("```python\n", 1)[1].split("```", 1)[0]
    assert "http://127.0.0.1:8000" in code
    result = subprocess.run(
        [sys.executable, "-c", code.replace("http://127.0.0.1:8000", shared_server.url)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    lines = result.stdout.splitlines()
    assert lines[0].startswith("Glass ")  # the shipped model on the generator's glass pair
    assert lines[2] == "lab/glass-1"  # the reference just registered is the nearest match
    assert lines[-1].startswith("400 unsupported_image pairs[0].tactile: GIF")


def test_the_curl_of_the_readme_answers_predictions(shared_server: ServerProcess) -> None:
    block = readme_curl_block()
    assert "http://127.0.0.1:8000" in block
    script = "set -euo pipefail\n" + block.replace("http://127.0.0.1:8000", shared_server.url).replace(
        "curl -s ", "curl -fsS "
    )
    result = subprocess.run(["bash", "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=60, check=False)
    assert result.returncode == 0, result.stderr[-2000:]
    assert '"predictions"' in result.stdout
    assert '"label":"Glass"' in result.stdout
