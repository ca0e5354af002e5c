"""The zero-shot gallery: bundled references (from the bundle) plus run-time ones (from a store).

Searches read an in-memory snapshot in this process; mutations go to the store, which is the
source of truth and tells the gallery when to rebuild its snapshot.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from service.bundle import References
from service.gallery.search import Match, Snapshot
from service.gallery.store import GalleryUnavailable, ReferenceConflict, Store

__all__ = ["Gallery"]

logger = logging.getLogger(__name__)


class Gallery:
    def __init__(self, bundled: References, store: Store) -> None:
        self.dim = bundled.embeddings.shape[1]
        self._bundled = bundled
        self._bundled_ids = set(bundled.ids.tolist())
        self._store = store
        self._snapshot = Snapshot.of(bundled, store.runtime())
        store.start(self._refresh)

    def _refresh(self) -> None:
        # One assignment: a search running now keeps the snapshot it took.
        self._snapshot = Snapshot.of(self._bundled, self._store.runtime())

    def __len__(self) -> int:
        return len(self._snapshot)

    def items(self) -> list[dict[str, str]]:
        return self._snapshot.items()

    def search(self, embeddings: np.ndarray, k: int) -> list[list[Match]]:
        """(B, D) L2-normalised -> for each row the k most similar references, best first."""
        return self._snapshot.search(embeddings, k)

    def add(self, ids: list[str], labels: list[str], embeddings: np.ndarray) -> None:
        """Register run-time references, all or none; bundled and registered ids cannot be reused."""
        taken = [i for i in ids if i in self._bundled_ids]
        if taken:
            raise ReferenceConflict(f"reference id {taken[0]!r} belongs to the bundled gallery; "
                                    "choose another id")
        if len(set(ids)) != len(ids):
            raise ReferenceConflict("reference ids in one request must be unique")
        self._store.insert(ids, labels, embeddings.astype(np.float32))

    def require_writable(self) -> None:
        """GalleryUnavailable now, before a registration spends inference on a write that cannot land."""
        status = self._store.status()
        if status["status"] != "ok":
            raise GalleryUnavailable(f"the gallery store is {status['status']} ({status.get('error')}); "
                                     "retry when /health/ready shows the gallery ok")

    def delete(self, ref_id: str) -> None:
        if ref_id in self._bundled_ids:
            raise ReferenceConflict(f"reference {ref_id!r} is part of the model bundle and cannot be "
                                    "deleted; only run-time references can")
        self._store.delete(ref_id)

    def status(self) -> dict[str, Any]:
        return {**self._store.status(), "bundled_references": len(self._bundled.ids)}

    def close(self) -> None:
        self._store.close()
