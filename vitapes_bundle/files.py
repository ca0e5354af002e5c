"""manifest.json on disk and the files it lists: reading and writing the manifest, the sha256 sums
of the bundle's files, and the check that every listed file is there with its sum.

Each failure raises BundleError with a message naming the file and the manifest field at fault.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from vitapes_bundle.errors import BundleError
from vitapes_bundle.manifest import MANIFEST, REQUIRED_FILES, Manifest
from vitapes_bundle.precisions import PrecisionEntry

__all__ = ["read_manifest", "sha256_of", "verify_files", "write_manifest"]


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def write_manifest(folder: Path, manifest: dict[str, Any]) -> None:
    """Fill in the sha256 sums of the bundle's files (REQUIRED_FILES and the precisions' model
    files), check the whole against the schema (vitapes_bundle/manifest.py), and write manifest.json.
    The exporter, the references and the quantize commands all write through this."""
    frames = ((manifest.get("preprocess") or {}).get("tactile_reference") or {}).get("frames", {})
    models = [
        f for p in manifest.get("precisions", {}).values() for f in PrecisionEntry.model_validate(p).model_files()
    ]
    names = [*REQUIRED_FILES, *models, *frames.values()]
    files = {n: {"sha256": sha256_of(folder / n)} for n in dict.fromkeys(names)}
    checked = Manifest.model_validate({**manifest, "files": files}).model_dump(mode="json")
    if checked.get("provenance") is None:  # a bundle from before provenance keeps its keys as they were
        checked.pop("provenance", None)
    (folder / MANIFEST).write_text(json.dumps(checked, indent=2) + "\n")


def read_manifest(folder: Path) -> Manifest:
    path = folder / MANIFEST
    if not path.is_file():
        raise BundleError(f"{path}: not found (is {folder} a model bundle?)")
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise BundleError(f"{path}: not valid JSON ({exc})") from exc
    try:
        return Manifest.model_validate(raw)
    except ValidationError as exc:
        first = exc.errors()[0]
        field = ".".join(str(p) for p in first["loc"]) or "(root)"
        raise BundleError(f"{path}: field '{field}': {first['msg']}") from exc


def verify_files(folder: Path, manifest: Manifest) -> None:
    for required in REQUIRED_FILES:
        if required not in manifest.files:
            raise BundleError(f"{folder / MANIFEST}: field 'files.{required}' is missing")
    for name, entry in manifest.files.items():
        path = folder / name
        if not path.is_file():
            raise BundleError(f"{path}: listed in manifest.json 'files' but not found")
        actual = sha256_of(path)
        if actual != entry.sha256:
            raise BundleError(
                f"{path}: sha256 {actual} does not match manifest.json 'files.{name}.sha256' {entry.sha256}"
            )
    for precision, p in manifest.precisions.items():
        for file in p.model_files():
            if file not in manifest.files:
                raise BundleError(
                    f"{folder / MANIFEST}: model file {file!r} of 'precisions.{precision}' is not listed "
                    "in 'files' (every model file needs its sha256)"
                )
    reference = manifest.preprocess.tactile_reference
    for sensor, file in reference.frames.items() if reference else ():
        if file not in manifest.files:
            raise BundleError(
                f"{folder / MANIFEST}: 'preprocess.tactile_reference.frames.{sensor}' {file!r} "
                "is not listed in 'files' (every frame needs its sha256)"
            )
