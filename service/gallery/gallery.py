"""The zero-shot gallery: bundled references (from the bundle) plus run-time ones (from a store).

Searches read an in-memory snapshot in this process; mutations go to the store, which is the
source of truth and tells the gallery when to rebuild its snapshot. A gallery of at least
`ann_threshold` run-time references asks the store for their nearest ones first (PostgreSQL with
pgvector: its HNSW index); a store that cannot answer (none, or the database failing) leaves the
exact search in memory, which always has every reference.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from service.gallery.search import Match, Snapshot, best_of, empty_references
from service.gallery.store import GalleryUnavailable, ReferenceConflict, Store
from service.settings import Settings
from vitapes_bundle.bundle import References

__all__ = ["DEFAULT_ANN_THRESHOLD", "Gallery"]

logger = logging.getLogger(__name__)

# Where the HNSW index starts to beat the matrix product (docs/gallery.md, Scale): the setting's default.
DEFAULT_ANN_THRESHOLD: int = Settings.model_fields["gallery_ann_threshold"].default


class Gallery:
    def __init__(self, bundled: References, store: Store, ann_threshold: int = DEFAULT_ANN_THRESHOLD) -> None:
        if ann_threshold < 1:
            raise ValueError("ann_threshold must be >= 1")
        self.dim = bundled.embeddings.shape[1]
        self.ann_threshold = ann_threshold
        self._bundled = bundled
        self._bundled_only = Snapshot.of(bundled, empty_references(self.dim))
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
        snapshot = self._snapshot
        if k > 0 and len(snapshot.runtime.ids) >= self.ann_threshold:
            runtime = self._store.nearest(embeddings, k)
            if runtime is not None:
                return best_of(self._bundled_only.search(embeddings, k), runtime, k)
        return snapshot.search(embeddings, k)

    def search_mode(self) -> str:
        """ "hnsw" when searches go to the store's index, else "exact" (in memory)."""
        store = self._store.status()
        uses_index = (
            len(self._snapshot.runtime.ids) >= self.ann_threshold
            and store["status"] == "ok"
            and store["ann"]["available"]
        )
        return "hnsw" if uses_index else "exact"

    def add(self, ids: list[str], labels: list[str], embeddings: np.ndarray) -> None:
        """Register run-time references, all or none; bundled and registered ids cannot be reused."""
        taken = [i for i in ids if i in self._bundled_ids]
        if taken:
            raise ReferenceConflict(f"reference id {taken[0]!r} belongs to the bundled gallery; choose another id")
        if len(set(ids)) != len(ids):
            raise ReferenceConflict("reference ids in one request must be unique")
        self._store.insert(ids, labels, embeddings.astype(np.float32))

    def require_writable(self) -> None:
        """GalleryUnavailable now, before a registration spends inference on a write that cannot land."""
        status = self._store.status()
        if status["status"] != "ok":
            raise GalleryUnavailable(
                f"the gallery store is {status['status']} ({status.get('error')}); "
                "retry when /health/ready shows the gallery ok"
            )

    def delete(self, ref_id: str) -> None:
        if ref_id in self._bundled_ids:
            raise ReferenceConflict(
                f"reference {ref_id!r} is part of the model bundle and cannot be deleted; only run-time references can"
            )
        self._store.delete(ref_id)

    def status(self) -> dict[str, Any]:
        return {
            **self._store.status(),
            "bundled_references": len(self._bundled.ids),
            "search": self.search_mode(),
            "ann_threshold": self.ann_threshold,
        }

    def close(self) -> None:
        self._store.close()
