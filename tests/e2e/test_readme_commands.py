"""The documented commands, run as they are written against a real server: the README's curl and
client example (what it prints compared with the README's printed lines), and docs/api.md's API
commands (curl, the example pairs)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from service.runtime_names import RUNTIME_NAMES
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


def readme_client_block() -> tuple[str, list[str]]:
    """The README's client example: its code, and the lines the README says it printed (the plain
    block right after the code)."""
    section = (ROOT / "README.md").read_text().split("### The Python client", 1)[1]
    code, after = section.split("```python\n", 1)[1].split("```", 1)
    printed = after.split("```\n", 1)[1].split("```", 1)[0]
    return code, printed.splitlines()


# What differs from run to run in the client example's printed lines, each replaced by a mask
# before the lines are compared; everything else (labels, words, punctuation, the integers: the
# 80 references, the 400 status) must be equal. In order:
VARYING = (
    # The gallery's reference ids: which of two near ties (0.987, 0.986) comes first depends on
    # the engine (OpenVINO and ONNX Runtime int8 ranked them in opposite orders).
    (re.compile(r"'\w+/\d+_\d+/\d+'"), "'<reference id>'"),
    # The runtime `auto` chose for this CPU (OpenVINO on a Sapphire Rapids, ONNX Runtime on a Zen 3),
    # which must still be one of the runtimes.
    (re.compile(rf"\b(?:{'|'.join(RUNTIME_NAMES)})$"), "<runtime>"),
    # Every decimal: scores and similarities (the engine and its precision), milliseconds and
    # pairs/s (the machine's load).
    (re.compile(r"-?\d+\.\d+"), "<decimal>"),
)


def masked(lines: list[str]) -> list[str]:
    out = []
    for line in lines:
        for pattern, mask in VARYING:
            line = pattern.sub(mask, line)
        out.append(line)
    return out


def test_the_masks_keep_labels_and_structure() -> None:
    """The comparison itself: another run's figures, ids and runtime pass; a changed label, a
    changed integer or a line more do not."""
    readme = ["Glass 0.995 234.197", "[('glass/1_2/3', 'Glass', 0.987)]", "80 {'pairs_per_s': 0.5} openvino"]
    today = ["Glass 1.0 42.27", "[('glass/4_5/6', 'Glass', -0.5)]", "80 {'pairs_per_s': 12.0} onnxruntime"]
    assert masked(today) == masked(readme)
    assert masked(["Metal 0.995 234.197", *readme[1:]]) != masked(readme)
    assert masked([*readme[:2], "81 {'pairs_per_s': 0.5} openvino"]) != masked(readme)
    assert masked([*readme[:2], "80 {'pairs_per_s': 0.5} tensorrt"]) != masked(readme)
    assert masked([*readme, "lab/glass-1"]) != masked(readme)


@pytest.mark.timeout(600)  # a server start and the block's ten calls, with room for a CPU 3x slower than ours
def test_the_client_example_of_the_readme_prints_what_the_readme_shows(shared_server: ServerProcess) -> None:
    code, expected = readme_client_block()
    assert "http://127.0.0.1:8000" in code
    assert len(expected) >= 5, expected  # the printed block was found
    result = subprocess.run(
        [sys.executable, "-c", code.replace("http://127.0.0.1:8000", shared_server.url)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    printed = result.stdout.splitlines()
    assert masked(printed) == masked(expected), f"the README's client example printed:\n{result.stdout}"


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
