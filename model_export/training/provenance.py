"""How a model was made: the resolved config, the code's commit, the data's split files and the
libraries, written beside every checkpoint and into the bundle's manifest (`provenance`).

With it, a bundle answers the questions a user asks of a model someone else trained: which recipe,
which code (and whether it had uncommitted changes), which data, which torch.
"""

from __future__ import annotations

import hashlib
import platform
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any

from model_export.training.options import TrainConfig

ROOT = Path(__file__).resolve().parents[2]
LIBRARIES = ("torch", "onnx", "onnxruntime")
# The files that say which pairs a data set holds: the split lists and the generator's record.
SPLIT_SUFFIXES = (".txt", ".csv", ".json")


def provenance(cfg: TrainConfig) -> dict[str, Any]:
    return {
        "config": cfg.model_dump(mode="json"),
        **git_state(ROOT),
        "data_files": data_fingerprint(cfg.data),
        "versions": versions(),
    }


def git_state(root: Path) -> dict[str, Any]:
    """{"commit": sha or None, "dirty": bool or None}: None where the code is not a git checkout."""
    try:
        commit = _git(root, "rev-parse", "HEAD").strip()
        dirty = bool(_git(root, "status", "--porcelain", "--untracked-files=no").strip())
    except (OSError, subprocess.CalledProcessError):
        return {"commit": None, "dirty": None}
    return {"commit": commit, "dirty": dirty}


def _git(root: Path, *args: str) -> str:
    return subprocess.run(
        ["git", "-C", str(root), *args], capture_output=True, text=True, check=True, timeout=30
    ).stdout


def data_fingerprint(data: Path) -> dict[str, str]:
    """sha256 of each split file at the top of the data folder (train.txt, test.txt, synth.json, ...)."""
    if not data.is_dir():
        return {}
    return {
        f.name: hashlib.sha256(f.read_bytes()).hexdigest()
        for f in sorted(data.iterdir())
        if f.is_file() and f.suffix in SPLIT_SUFFIXES
    }


def versions() -> dict[str, str | None]:
    found: dict[str, str | None] = {"python": platform.python_version()}
    for name in LIBRARIES:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = None
    return found
