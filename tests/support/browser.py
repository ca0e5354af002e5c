"""Debian's chromium for the browser tests, installed by install_chromium.sh when missing."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

INSTALL = Path(__file__).resolve().parent / "install_chromium.sh"


def chromium_path() -> str:
    found = shutil.which("chromium")
    if found is None:
        subprocess.run(["bash", str(INSTALL)], check=True, timeout=900)
        found = shutil.which("chromium")
    if found is None:
        raise RuntimeError(f"no chromium after {INSTALL}")
    return found
