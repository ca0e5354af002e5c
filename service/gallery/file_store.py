"""The embedded default store: `<data_dir>/<model name>/references.npz`, one process, nothing to install.

Every change rewrites the file atomically (temporary file, fsync, rename), so a crash in the middle
of a write leaves the previous file intact.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import re
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from service.errors import BundleError, StorageFull, UnknownReference
from service.gallery.search import Match, apply_change, empty_references
from service.gallery.store import ReferenceConflict, stale_hint
from vitapes_bundle.bundle import References

__all__ = ["FileStore", "read_npz", "write_npz_atomic"]

logger = logging.getLogger(__name__)


class FileStore:
    backend = "file"

    def __init__(self, data_dir: Path, model_name: str, dim: int, version: str | None = None) -> None:
        """One model's run-time references; with `version`, that version's own: embeddings of
        one version are never compared with another's (a new version starts with none of them)."""
        self._model_dir = data_dir / model_name
        self._legacy = self._model_dir / "references.npz"  # before references were kept per version
        self.path = self._model_dir / _folder(version) / "references.npz" if version else self._legacy
        self.dim = dim
        self._lock = threading.Lock()
        self._refs = empty_references(dim)
        self._stale: dict[str, int] = {}
        self._on_change: Callable[[], None] = lambda: None

    def start(self, on_change: Callable[[], None]) -> None:
        # A data dir from before per-version references: its file is taken as this version's, and
        # the next change writes it to this version's own place.
        source = self._legacy if not self.path.exists() and self._legacy.exists() else self.path
        self._refs = read_npz(source, self.dim)
        self._stale = self._count_stale()
        self._on_change = on_change
        on_change()

    def _count_stale(self) -> dict[str, int]:
        """Run-time references registered under other versions of the model, by version: kept on
        disk, never searched by this one (register them again to use them). Counted once, at start:
        in one process the other versions' files do not change while this one is served."""
        found = {}
        for path in sorted(self._model_dir.glob("*/references.npz")):
            if path != self.path:
                with contextlib.suppress(Exception):
                    found[path.parent.name] = len(read_npz(path, self.dim).ids)
        return found

    def _stale_hint(self, ref_id: str) -> str:
        """Where an id this version does not hold is registered under another version, say so."""
        for path in sorted(self._model_dir.glob("*/references.npz")):
            if path != self.path and ref_id in set(read_npz(path, self.dim).ids.tolist()):
                return stale_hint(path.parent.name)
        return ""

    def runtime(self) -> References:
        return self._refs

    def insert(self, ids: list[str], labels: list[str], embeddings: np.ndarray) -> None:
        with self._lock:
            known = set(self._refs.ids.tolist())
            taken = [i for i in ids if i in known]
            if taken:
                raise ReferenceConflict(
                    f"reference id {taken[0]!r} is already registered; DELETE "
                    f"/references/{taken[0]} first to replace it"
                )
            added = References(embeddings.astype(np.float32), np.array(ids, str), np.array(labels, str))
            self._commit(apply_change(self._refs, (), added))

    def delete(self, ref_id: str) -> None:
        with self._lock:
            if ref_id not in set(self._refs.ids.tolist()):
                raise UnknownReference(f"no reference with id {ref_id!r}{self._stale_hint(ref_id)}")
            self._commit(apply_change(self._refs, [ref_id], empty_references(self.dim)))

    def _commit(self, refs: References) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # str arrays on disk: object arrays would need pickle to load
        write_npz_atomic(
            self.path,
            embeddings=refs.embeddings,
            ids=np.array(refs.ids.tolist(), str),
            labels=np.array(refs.labels.tolist(), str),
        )
        self._refs = refs
        self._on_change()

    def nearest(self, queries: np.ndarray, k: int) -> list[list[Match]] | None:  # noqa: ARG002
        return None  # no index: the Gallery's exact search in memory is the search

    def status(self) -> dict[str, Any]:
        return {
            "backend": self.backend,
            "status": "ok",
            "runtime_references": len(self._refs.ids),
            "stale_references": dict(self._stale),
            "ann": {"available": False, "detail": "the file store searches in memory (exact)"},
        }

    def close(self) -> None:
        pass


def _folder(version: str) -> str:
    """A version as a folder name (versions are free text in a manifest)."""
    return re.sub(r"[^A-Za-z0-9._-]", "_", version) or "_"


def read_npz(path: Path, dim: int) -> References:
    """The references in a file store's file; empty if there is none or it is unreadable."""
    if not path.exists():
        return empty_references(dim)
    try:
        with np.load(path, allow_pickle=False) as data:
            refs = References(
                data["embeddings"].astype(np.float32), data["ids"].astype(str), data["labels"].astype(str)
            )
    except Exception as exc:  # a corrupt store must not stop the service from serving
        logger.error("ignoring unreadable run-time references %s: %s", path, exc)
        return empty_references(dim)
    if refs.embeddings.ndim != 2 or refs.embeddings.shape[1] != dim:
        raise BundleError(
            f"{path}: embeddings of shape {refs.embeddings.shape} do not fit this model "
            f"(dim {dim}); move the file away to start afresh"
        )
    return refs


def write_npz_atomic(path: Path, **arrays: Any) -> None:
    """Write to a temporary file in the same folder, fsync, then rename over `path`.

    A full disk raises StorageFull (507); the temporary file is removed and `path` is left as it was,
    and the caller keeps serving what it had (FileStore assigns its references only after the write)."""
    try:
        _write_npz_atomic(path, **arrays)
    except OSError as exc:
        if exc.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        logger.error("disk full writing %s: %s", path, exc)
        raise StorageFull(
            f"the disk holding {path.parent} is full; nothing was changed. Free space "
            "(or delete run-time references) and retry"
        ) from None


def _write_npz_atomic(path: Path, **arrays: Any) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
