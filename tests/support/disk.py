"""A disk that really fills up: for the full-disk tests and bench.chaos."""

from __future__ import annotations

import os
from pathlib import Path


def fill(disk: Path) -> Path:
    """Write zeros until the disk refuses (unbuffered, so the refusal comes from the write); -> the
    file to delete to free the disk again."""
    filler = disk / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT)
    try:
        while os.write(fd, b"\0" * 4096):
            pass
    except OSError:
        pass
    finally:
        os.close(fd)
    return filler
