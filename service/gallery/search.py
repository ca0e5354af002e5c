"""In-memory matching: one immutable matrix of every reference, swapped whole on each change.

Rows are L2-normalised, so cosine similarity is one matrix product per batch. A search takes the
current snapshot once and never sees a half-applied change: writers build a new snapshot and
replace the reference to it (copy on write, O(references) per change).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from service.bundle import References

__all__ = ["Match", "Snapshot", "apply_change", "empty_references"]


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
        keep = np.fromiter((i not in gone for i in current.ids.tolist()), bool, len(current.ids))
        current = References(current.embeddings[keep], current.ids[keep], current.labels[keep])
    if not len(added.ids):
        return current
    return References(np.concatenate([current.embeddings, added.embeddings.astype(np.float32)]),
                      np.concatenate([current.ids.astype(str), added.ids.astype(str)]),
                      np.concatenate([current.labels.astype(str), added.labels.astype(str)]))


@dataclass(frozen=True)
class Snapshot:
    """Bundled references first, then run-time ones: (R, D) float32 and R ids and labels."""

    embeddings: np.ndarray
    ids: list[str]
    labels: list[str]
    bundled: int

    @classmethod
    def of(cls, bundled: References, runtime: References) -> Snapshot:
        return cls(np.concatenate([bundled.embeddings, runtime.embeddings]),
                   [*bundled.ids.tolist(), *runtime.ids.tolist()],
                   [*bundled.labels.tolist(), *runtime.labels.tolist()], len(bundled.ids))

    def search(self, queries: np.ndarray, k: int) -> list[list[Match]]:
        """(B, D) L2-normalised -> for each row the k most similar references, best first."""
        n = len(self.ids)
        if k <= 0 or n == 0:
            return [[] for _ in range(len(queries))]
        sims = queries @ self.embeddings.T  # (B, R)
        k = min(k, n)
        # argpartition finds the k best in O(R); only those k are sorted.
        top = np.argpartition(-sims, k - 1, axis=1)[:, :k] if k < n else np.tile(np.arange(n), (len(sims), 1))
        order = np.argsort(-np.take_along_axis(sims, top, axis=1), axis=1, kind="stable")
        top = np.take_along_axis(top, order, axis=1)
        return [[Match(self.ids[j], self.labels[j], float(sims[b, j])) for j in row] for b, row in enumerate(top)]

    def items(self) -> list[dict[str, str]]:
        return [{"id": i, "label": lab, "source": "bundled" if n < self.bundled else "runtime"}
                for n, (i, lab) in enumerate(zip(self.ids, self.labels, strict=True))]
