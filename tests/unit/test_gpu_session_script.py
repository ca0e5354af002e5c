"""bench/gpu_session.sh picks its interpreter: `$PY` when set, else the project's .venv/bin/python
where `make setup` made one (it has torch), else `python3` (the GPU machine has no virtualenv); and
docs/performance.md's dry-run command runs as it is written there, from the repository root."""

from __future__ import annotations

import json
import os
import re
import shutil
import stat
import subprocess
import time
from pathlib import Path

import pytest

from tests.unit.test_gpu_session import STEPS, check_returnable

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "bench" / "gpu_session.sh"


def documented_dry_run() -> str:
    """The dry-run command of docs/performance.md ("GPU: the prepared session"), as written there."""
    doc = (ROOT / "docs" / "performance.md").read_text()
    found = re.findall(r"`(OUT=\S+ bash bench/gpu_session\.sh --dry-run)`", doc)
    assert len(found) == 1, found
    return str(found[0])


def stub(path: Path, name: str) -> None:
    """An interpreter that only says which one it is and what it was asked to run."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(f'#!/bin/sh\necho "{name} $*"\n')
    path.chmod(path.stat().st_mode | stat.S_IXUSR)


@pytest.mark.parametrize(
    ("venv", "py", "runs"),
    [
        (True, None, "venv"),
        (True, "", "venv"),  # an empty PY is no choice, as ${PY:-} reads it
        (False, None, "python3"),
        (True, "chosen", "chosen"),
        (False, "chosen", "chosen"),
    ],
)
def test_the_script_runs_py_else_the_venv_else_python3(tmp_path: Path, venv: bool, py: str | None, runs: str) -> None:
    tree = tmp_path / "tree"  # the script cds to the folder above its own: a repository of its own here
    (tree / "bench").mkdir(parents=True)
    shutil.copy(SCRIPT, tree / "bench" / SCRIPT.name)
    if venv:
        stub(tree / ".venv" / "bin" / "python", "venv")
    stub(tmp_path / "path" / "python3", "python3")
    stub(tmp_path / "chosen", "chosen")
    env = {k: v for k, v in os.environ.items() if k not in ("PY", "OUT")}
    env["PATH"] = f"{tmp_path / 'path'}{os.pathsep}{env.get('PATH', '')}"
    if py is not None:
        env["PY"] = str(tmp_path / py) if py else ""
    done = subprocess.run(
        ["bash", str(tree / "bench" / SCRIPT.name), "--dry-run"],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == f"{runs} -m bench.gpu_session --out out/gpu_session --dry-run"


@pytest.mark.slow
@pytest.mark.torch
@pytest.mark.timeout(900)
def test_the_documented_dry_run_runs_as_written() -> None:
    """No PY, from the repository root: the script finds the virtualenv's python (which has torch)
    by itself. It writes where the command says (OUT) and keeps its data under runs/gpu_session, the
    default --work, which later runs reuse."""
    command = documented_dry_run()
    out = Path(command.split()[0].removeprefix("OUT="))
    env = {k: v for k, v in os.environ.items() if k not in ("PY", "OUT")}
    started = time.time()
    done = subprocess.run(
        ["bash", "-c", command], cwd=ROOT, env=env, capture_output=True, text=True, timeout=840, check=False
    )
    assert done.returncode == 0, done.stderr[-4000:]
    assert (out / "summary.json").stat().st_mtime >= started - 1  # this run's, not one left before
    summary = json.loads((out / "summary.json").read_text())
    assert [(s["name"], s["status"]) for s in summary["steps"]] == [(name, "done") for name in STEPS]
    assert summary["dry_run"] is True
    assert summary["device"] == "cpu"
    check_returnable(out)
