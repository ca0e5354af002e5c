"""The README's layout table ("Where things are") names only what the tree holds: every backticked
path of it, and every file it links, exists. A row's paths are relative to its folder (the first
column), or else to the repository root (`pyproject.toml`); a backticked word is a path when it
has a dot, a slash or a hyphen in it (`app.py`, `client/`, `vitapes-tag-synth`), not when it is a
name or a command (`Engine`, `make lock`)."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SECTION = "## Where things are"
PATH = re.compile(r"\.?\w[\w.-]*(?:/[\w.-]+)*/?")


def layout_rows() -> list[tuple[str, str]]:
    """(folder, what lives there) of each row of the table, the folder's backticks removed."""
    readme = (ROOT / "README.md").read_text()
    assert SECTION in readme, f"README.md has no section {SECTION!r}"
    section = readme.split(SECTION, 1)[1].split("\n## ", 1)[0]
    rows = []
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 2 and cells[0].startswith("`"):
            rows.append((cells[0].strip("`"), cells[1]))
    return rows


def is_path(word: str) -> bool:
    return bool(PATH.fullmatch(word)) and any(c in word for c in "./-")


def named_paths(folder: str, text: str) -> list[str]:
    """The paths a row names: backticked ones and link targets, as the README writes them."""
    words = [w for w in re.findall(r"`([^`]+)`", text) if is_path(w)]
    links = [t for t in re.findall(r"\]\(([^)#\s]+)", text) if "://" not in t]
    return [folder, *words, *links]


def exists(folder: str, path: str) -> bool:
    return (ROOT / folder / path).exists() or (ROOT / path).exists()


def test_every_path_of_the_layout_table_exists() -> None:
    rows = layout_rows()
    assert len(rows) >= 10, rows  # the table was found and read
    named = [(folder, path) for folder, text in rows for path in named_paths(folder, text)]
    missing = [
        path if path == folder else f"{path} (row {folder})" for folder, path in named if not exists(folder, path)
    ]
    assert not missing, f"README.md's {SECTION!r} names what the tree does not hold: {', '.join(missing)}"
    assert len(named) > 40, named  # the parser reads the rows' backticked paths


def test_a_path_that_is_not_there_is_named() -> None:
    """The check itself: a made-up file in a row is reported, a class name or a command is not a path."""
    paths = named_paths("bench/", "`loadtest.py`, `gpu_nowhere.sh`, the `Engine`, `make setup`")
    assert paths == ["bench/", "loadtest.py", "gpu_nowhere.sh"]
    assert [p for p in paths if not exists("bench/", p)] == ["gpu_nowhere.sh"]
