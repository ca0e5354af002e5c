"""The contract is exact: schemathesis, with every check it has (stateful phase included), against a
real server finds no request where the server and openapi.json disagree. The status codes it
expects are in schemathesis.toml next to this file, with the reasons."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from xml.etree import ElementTree

import pytest

from tests.helpers import ServerProcess

CONFIG = Path(__file__).with_name("schemathesis.toml")
# Bounded so that the run takes about a minute on a quiet 2-core machine; the seed makes a failure
# reproducible (`st replay` needs the same seed and server settings).
MAX_EXAMPLES = 40
SEED = 2


@pytest.mark.slow
@pytest.mark.timeout(900)  # schemathesis's own run is limited to 600 s below
def test_schemathesis_finds_no_mismatch(start_server: Callable[..., ServerProcess], tmp_path: Path) -> None:
    server = start_server(VITAPES_MAX_DELAY_MS="2")
    junit = tmp_path / "schemathesis.xml"
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "schemathesis.cli",
            "--config-file",
            str(CONFIG),
            "run",
            f"{server.url}/openapi.json",
            "--checks",
            "all",
            "--phases",
            "examples,coverage,fuzzing,stateful",
            "-n",
            str(MAX_EXAMPLES),
            "--seed",
            str(SEED),
            "--workers",
            "1",
            "--generation-database",
            "none",
            "--no-color",
            "--continue-on-failure",
            "--report",
            "junit",
            "--report-junit-path",
            str(junit),
        ],
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    summary = run.stdout[run.stdout.find("FAILURES") :] if "FAILURES" in run.stdout else run.stdout[-3000:]
    assert run.returncode == 0, f"schemathesis found mismatches:\n{summary}\n{run.stderr[-2000:]}"
    suites = ElementTree.parse(junit).getroot()
    cases = suites.findall(".//testcase")
    assert len(cases) >= 16, "every operation of openapi.json was tested"
    assert not suites.findall(".//failure"), summary
    assert not suites.findall(".//error"), summary
    assert "Traceback" not in server.log()
