"""In-memory matching: one immutable matrix of every reference, swapped whole on each change.

Rows are L2-normalised, so cosine similarity is one matrix product per batch (per part: bundled and
run-time). A search takes the current snapshot once and never sees a half-applied change: writers
build new arrays and replace the snapshot (copy on write, O(references) per change).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from vitapes_bundle.bundle import References

__all__ = ["Match", "Snapshot", "apply_change", "best_of", "empty_references"]


@dataclass(frozen=True)
class Match:
    id: str
    label: str
    similarity: float


def empty_references(dim: int) -> References:
    return References(np.zeros((0, dim), np.float32), np.array([], str), np.array([], str))


def apply_change(current: References, deleted: Iterable[str], added: References) -> References:
    """`current` less the `deleted` ids and less any id in `added`, then `added` appended in order."""
    gone = set(deleted) | set(added.ids.tolist())
    if gone and len(current.ids):
        keep = _rows_not_in(current.ids, gone)
        if not keep.all():
            current = References(current.embeddings[keep], current.ids[keep], current.labels[keep])
    if not len(added.ids):
        return current
    # Object arrays: a fixed-width str array would spend the longest id's width on every row.
    return References(
        np.concatenate([current.embeddings, added.embeddings.astype(np.float32)]),
        np.concatenate([current.ids.astype(object), added.ids.astype(object)]),
        np.concatenate([current.labels.astype(object), added.labels.astype(object)]),
    )


def best_of(a: list[list[Match]], b: list[list[Match]], k: int) -> list[list[Match]]:
    """Per query, the k most similar of two best-first candidate lists (say bundled and run-time)."""
    return [sorted(x + y, key=lambda m: -m.similarity)[:k] for x, y in zip(a, b, strict=True)]


def _rows_not_in(ids: np.ndarray, gone: set[str]) -> np.ndarray:
    """(R,) bool: True where ids[r] is not in `gone`. A few ids (the usual change): one vectorised
    comparison each; many: one pass with a set."""
    if len(gone) <= 16:
        keep = np.ones(len(ids), bool)
        for ref_id in gone:
            keep &= ids != ref_id
        return keep
    return np.fromiter((i not in gone for i in ids.tolist()), bool, len(ids))


@dataclass(frozen=True)
class Snapshot:
    """Bundled references, then run-time ones; searched side by side, never copied together, so a
    replica holds each run-time matrix once (and twice only while a change builds the next one)."""

    bundled: References
    runtime: References

    @classmethod
    def of(cls, bundled: References, runtime: References) -> Snapshot:
        return cls(bundled, runtime)

    def __len__(self) -> int:
        return len(self.bundled.ids) + len(self.runtime.ids)

    def _entry(self, j: int) -> tuple[str, str]:
        nb = len(self.bundled.ids)
        part, row = (self.bundled, j) if j < nb else (self.runtime, j - nb)
        return str(part.ids[row]), str(part.labels[row])

    def search(self, queries: np.ndarray, k: int) -> list[list[Match]]:
        """(B, D) L2-normalised -> for each row the k most similar references, best first."""
        n = len(self)
        if k <= 0 or n == 0:
            return [[] for _ in range(len(queries))]
        sims = np.concatenate([queries @ self.bundled.embeddings.T, queries @ self.runtime.embeddings.T], axis=1)
        k = min(k, n)
        # argpartition finds the k best in O(R); only those k are sorted.
        top = np.argpartition(-sims, k - 1, axis=1)[:, :k] if k < n else np.tile(np.arange(n), (len(sims), 1))
        order = np.argsort(-np.take_along_axis(sims, top, axis=1), axis=1, kind="stable")
        top = np.take_along_axis(top, order, axis=1)
        return [[Match(*self._entry(int(j)), float(sims[b, j])) for j in row] for b, row in enumerate(top)]

    def items(self) -> list[dict[str, str]]:
        return [
            {"id": str(i), "label": str(lab), "source": source}
            for part, source in ((self.bundled, "bundled"), (self.runtime, "runtime"))
            for i, lab in zip(part.ids.tolist(), part.labels.tolist(), strict=True)
        ]
