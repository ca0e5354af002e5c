"""The recipe for "a new head" in docs/development.md lists the files a head really touches: every
non-test file of the project that names one of the material model's heads (as a name, a string of
its own, or its `<head>_of` labelling function) is one the recipe lists, and the declaration is there."""

from __future__ import annotations

import re
import tokenize
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("model_export", "service", "vitapes_bundle", "bench")
PROBES = ("hardness", "texture")  # heads whose words nothing else in the project uses


def names_head(path: Path, head: str) -> bool:
    with path.open("rb") as f:
        for tok in tokenize.tokenize(f.readline):
            if tok.type == tokenize.NAME and tok.string in (head, f"{head}_of"):
                return True
            if tok.type == tokenize.STRING and tok.string[:1] in "'\"" and tok.string.strip("'\"") == head:
                return True
    return False


def files_naming(head: str) -> set[str]:
    return {
        p.relative_to(ROOT).as_posix()
        for package in PACKAGES
        for p in (ROOT / package).rglob("*.py")
        if "proto" not in p.parts and names_head(p, head)
    }


def recipe_files() -> set[str]:
    text = (ROOT / "docs" / "development.md").read_text()
    recipe = re.search(r"- \*\*A new output head\*\*(.*?)\n- \*\*", text, re.S)
    assert recipe, "docs/development.md has no 'A new output head' recipe"
    return set(re.findall(r"`((?:model_export|service|vitapes_bundle|bench)/[\w/]+\.py)`", recipe.group(1)))


def test_every_file_that_names_a_head_is_in_the_recipe() -> None:
    listed = recipe_files()
    for path in listed:
        assert (ROOT / path).is_file(), f"the recipe names {path}, which does not exist"
    for head in PROBES:
        found = files_naming(head)
        assert "model_export/heads.py" in found, f"{head} is not declared in model_export/heads.py"
        unlisted = found - listed
        assert not unlisted, f"{sorted(unlisted)} name the head {head!r} but the recipe does not list them"


def test_the_probe_finds_a_head_named_in_code(tmp_path: Path) -> None:
    named = tmp_path / "a.py"
    named.write_text('COLUMNS = ("hardness", "hardness_top1")\n')
    described = tmp_path / "b.py"
    described.write_text('"""Heads: category, hardness, texture."""\nrelief = 1\n')
    assert names_head(named, "hardness")
    assert not names_head(described, "hardness")
