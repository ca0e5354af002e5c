"""The zero-shot gallery: bundled references plus references registered at run time.

Matching is cosine similarity (all rows are L2-normalised, so a matrix product). Run-time
references persist in `<data_dir>/<model name>/references.npz`, written atomically (temporary file,
fsync, rename), so a crash in the middle of a write leaves the previous file intact.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import tempfile
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from service.bundle import References
from service.errors import BundleError, ServiceError, StorageFull, UnknownReference

logger = logging.getLogger(__name__)


class ReferenceConflict(ServiceError):
    code = "reference_conflict"


@dataclass(frozen=True)
class Match:
    id: str
    label: str
    similarity: float


class Gallery:
    def __init__(self, bundled: References, data_dir: Path, model_name: str) -> None:
        self.dim = bundled.embeddings.shape[1]
        self._bundled_ids = set(bundled.ids.tolist())
        self._store = data_dir / model_name / "references.npz"
        self._lock = threading.Lock()
        self._bundled = bundled
        runtime = self._load_runtime()
        self._runtime_ids: list[str] = runtime.ids.tolist()
        self._runtime_labels: list[str] = runtime.labels.tolist()
        self._runtime_emb = runtime.embeddings
        self._rebuild()

    def _load_runtime(self) -> References:
        empty = References(np.zeros((0, self.dim), np.float32), np.array([], str), np.array([], str))
        if not self._store.exists():
            return empty
        try:
            with np.load(self._store, allow_pickle=False) as data:
                refs = References(data["embeddings"].astype(np.float32), data["ids"].astype(str),
                                  data["labels"].astype(str))
        except Exception as exc:  # a corrupt store must not stop the service from serving
            logger.error("ignoring unreadable run-time references %s: %s", self._store, exc)
            return empty
        if refs.embeddings.ndim != 2 or refs.embeddings.shape[1] != self.dim:
            raise BundleError(f"{self._store}: embeddings of dim {refs.embeddings.shape} do not fit "
                              f"this model (dim {self.dim}); move the file away to start afresh")
        return refs

    def _rebuild(self) -> None:
        self._emb = np.concatenate([self._bundled.embeddings, self._runtime_emb])
        self._ids = [*self._bundled.ids.tolist(), *self._runtime_ids]
        self._labels = [*self._bundled.labels.tolist(), *self._runtime_labels]

    def __len__(self) -> int:
        return len(self._ids)

    def items(self) -> list[dict[str, str]]:
        bundled = len(self._bundled.ids)
        return [{"id": i, "label": lab, "source": "bundled" if n < bundled else "runtime"}
                for n, (i, lab) in enumerate(zip(self._ids, self._labels, strict=True))]

    def search(self, embeddings: np.ndarray, k: int) -> list[list[Match]]:
        """(B, D) L2-normalised -> for each row the k most similar references, best first."""
        emb, ids, labels = self._emb, self._ids, self._labels  # one consistent snapshot
        if k <= 0 or not ids:
            return [[] for _ in range(len(embeddings))]
        sims = embeddings @ emb.T  # (B, R)
        k = min(k, len(ids))
        top = np.argsort(-sims, axis=1)[:, :k]
        return [[Match(ids[j], labels[j], float(sims[b, j])) for j in row] for b, row in enumerate(top)]

    def add(self, ids: list[str], labels: list[str], embeddings: np.ndarray) -> None:
        """Register (or replace) run-time references; bundled ids cannot be replaced."""
        taken = [i for i in ids if i in self._bundled_ids]
        if taken:
            raise ReferenceConflict(f"reference id {taken[0]!r} belongs to the bundled gallery; "
                                    "choose another id")
        if len(set(ids)) != len(ids):
            raise ReferenceConflict("reference ids in one request must be unique")
        with self._lock, self._restored_on_failure():
            keep = [n for n, i in enumerate(self._runtime_ids) if i not in set(ids)]
            self._runtime_ids = [self._runtime_ids[n] for n in keep] + list(ids)
            self._runtime_labels = [self._runtime_labels[n] for n in keep] + list(labels)
            self._runtime_emb = np.concatenate([self._runtime_emb[keep], embeddings.astype(np.float32)])
            self._persist()
            self._rebuild()

    def delete(self, ref_id: str) -> None:
        if ref_id in self._bundled_ids:
            raise ReferenceConflict(f"reference {ref_id!r} is part of the model bundle and cannot be "
                                    "deleted; only run-time references can")
        with self._lock, self._restored_on_failure():
            if ref_id not in self._runtime_ids:
                raise UnknownReference(f"no reference with id {ref_id!r}")
            n = self._runtime_ids.index(ref_id)
            del self._runtime_ids[n], self._runtime_labels[n]
            self._runtime_emb = np.delete(self._runtime_emb, n, axis=0)
            self._persist()
            self._rebuild()

    @contextlib.contextmanager
    def _restored_on_failure(self) -> Iterator[None]:
        """A change that could not be persisted (full disk) is not served either."""
        saved = list(self._runtime_ids), list(self._runtime_labels), self._runtime_emb
        try:
            yield
        except BaseException:
            self._runtime_ids, self._runtime_labels, self._runtime_emb = saved
            raise

    def _persist(self) -> None:
        self._store.parent.mkdir(parents=True, exist_ok=True)
        write_npz_atomic(self._store, embeddings=self._runtime_emb,
                         ids=np.array(self._runtime_ids, dtype=str),
                         labels=np.array(self._runtime_labels, dtype=str))


def write_npz_atomic(path: Path, **arrays: Any) -> None:
    """Write to a temporary file in the same folder, fsync, then rename over `path`.

    A full disk raises StorageFull; the temporary file is removed and `path` is left as it was."""
    try:
        _write_npz_atomic(path, **arrays)
    except OSError as exc:
        if exc.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        logger.error("disk full writing %s: %s", path, exc)
        raise StorageFull(f"the disk holding {path.parent} is full; nothing was changed. Free space "
                          "(or delete run-time references) and retry") from None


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
