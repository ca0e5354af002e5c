"""The model repository (VITAPES_MODEL_REPOSITORY): a folder of bundles, laid out as Triton's.

Each folder directly under the repository is one model, in either of two layouts:
- a bundle (a `manifest.json` inside): one version, the manifest's;
- numbered subfolders, each a bundle (`my-model/1/`, `my-model/2/`, ...): the highest number is
  served (Triton's default version policy, "latest").
A model is named by its manifest, not by its folder; two folders whose manifests share a name are
a problem the scan reports. The scan reads only manifests: a bundle is verified (sha256, gates)
when it is loaded.

A load or unload request may carry Triton's body, `{"parameters": {...}}`; `check_request` refuses
every parameter this server would not honour (a `config` override, `file:` uploads,
`unload_dependents: true`) instead of loading from the folder as if it had not been sent.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from service.errors import UnsupportedRequest

MANIFEST = "manifest.json"

# The parameters each action honours, with the one value it honours. A load takes none: models come
# from the folder as they are there. An unload takes `unload_dependents: false`, which tritonclient
# sends on every unload: no model here depends on another, so the model named is all it unloads.
HONOURED: dict[str, dict[str, Any]] = {"load": {}, "unload": {"unload_dependents": False}}
SUPPORTED = {
    "load": "this server loads models only from its folder (VITAPES_MODEL_REPOSITORY, or VITAPES_MODEL_DIR), "
    'as they are there: no uploaded files and no config overrides; send no body, {} or {"parameters": {}}',
    "unload": "this server unloads only the model named (no model here depends on another); send no body, "
    '{} or {"parameters": {"unload_dependents": false}}',
}


@dataclass(frozen=True)
class Entry:
    """The version of a model the repository offers now."""

    name: str
    version: str  # the manifest's
    path: Path  # the bundle folder
    folder: str  # the model's folder in the repository
    stamp: tuple[str, int]  # what a poll compares: the bundle's folder and its manifest's mtime

    @property
    def label(self) -> str:
        return f"{self.name}:{self.version}"


def bundle_entry(path: Path, folder: str) -> Entry:
    """The entry of one bundle folder; ValueError when its manifest cannot be read."""
    manifest = path / MANIFEST
    try:
        data = json.loads(manifest.read_text())
        name, version = str(data["name"]), str(data["version"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{manifest}: not a readable bundle manifest ({type(exc).__name__}: {exc})") from None
    return Entry(name, version, path, folder, (str(path), manifest.stat().st_mtime_ns))


def model_entry(folder: Path) -> Entry | None:
    """The version a model folder offers: itself, or its highest numbered subfolder; None if neither."""
    if (folder / MANIFEST).is_file():
        return bundle_entry(folder, folder.name)
    numbered = sorted(
        (int(p.name), p) for p in folder.iterdir() if p.is_dir() and p.name.isdigit() and (p / MANIFEST).is_file()
    )
    if not numbered:
        return None
    return bundle_entry(numbered[-1][1], folder.name)


def scan(root: Path) -> tuple[dict[str, Entry], list[str]]:
    """Every model the repository offers, by name, and the problems found (in words)."""
    if not root.is_dir():
        return {}, [f"the model repository {root} is not a folder (VITAPES_MODEL_REPOSITORY)"]
    found: dict[str, Entry] = {}
    problems = []
    for folder in sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")):
        try:
            entry = model_entry(folder)
        except ValueError as exc:
            problems.append(str(exc))
            continue
        if entry is None:
            continue  # not a model folder (no manifest, no numbered versions)
        if entry.name in found:
            problems.append(f"{folder}: model {entry.name!r} is also in {found[entry.name].path}; the first is served")
            continue
        found[entry.name] = entry
    return found, problems


def check_request(body: bytes | bytearray, action: str) -> None:
    """The body of a repository `action` ("load" or "unload"): empty, or a JSON object whose only
    key is `parameters`, each of them honoured (HONOURED); else UnsupportedRequest, naming what
    was asked and saying what the server does."""
    if not body.strip():
        return
    try:
        request = json.loads(body)
    except (ValueError, RecursionError):  # not JSON, not UTF-8, or nested past the parser's depth
        request = None
    if not isinstance(request, dict):
        raise UnsupportedRequest(f"the {action} request's body is not a JSON object; {SUPPORTED[action]}")
    for key in request:
        if key != "parameters":
            raise UnsupportedRequest(f"the {action} request's key {key!r} is not supported; {SUPPORTED[action]}")
    parameters = request.get("parameters", {})
    if not isinstance(parameters, dict):
        raise UnsupportedRequest(f"the {action} request's 'parameters' is not a JSON object; {SUPPORTED[action]}")
    honoured = HONOURED[action]
    for key, value in parameters.items():
        # the type too: JSON's 0 is not false, though Python's 0 == False
        if key in honoured and type(value) is type(honoured[key]) and value == honoured[key]:
            continue
        given = f" = {json.dumps(value)[:40]}" if key in honoured else ""  # an upload's value is no help
        raise UnsupportedRequest(f"the {action} parameter {key!r}{given} is not supported; {SUPPORTED[action]}")
