"""What every gallery store offers: the run-time references of one model, and changes to them.

A store is the source of truth for run-time references; the Gallery keeps the in-memory copy that
searches read, and the store calls `on_change` after every change it has applied (its own writes,
and for a shared store those of other replicas).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from service.errors import GalleryUnavailable, ReferenceConflict
from service.gallery.search import Match
from vitapes_bundle.bundle import References

__all__ = ["GalleryUnavailable", "ReferenceConflict", "Store", "stale_hint"]  # the errors live in service.errors


class Store(Protocol):
    backend: str

    def start(self, on_change: Callable[[], None]) -> None:
        """Load what is stored (or note that it cannot yet) and begin following changes."""

    def runtime(self) -> References:
        """The run-time references as last known, in the store's canonical order."""

    def insert(self, ids: list[str], labels: list[str], embeddings: np.ndarray) -> None:
        """Add all items or none; ReferenceConflict if any id is already registered."""

    def delete(self, ref_id: str) -> None:
        """Remove one item; UnknownReference if it is not registered."""

    def nearest(self, queries: np.ndarray, k: int) -> list[list[Match]] | None:
        """(B, D) L2-normalised -> the k nearest run-time references per row from an index the store
        keeps, best first; None when it has none (the Gallery then searches exactly, in memory)."""

    def status(self) -> dict[str, Any]:
        """{"backend", "status": "ok" | "degraded", "ann": {"available", "detail"}, ...} for
        readiness detail and /stats."""

    def close(self) -> None: ...


def stale_hint(version: str) -> str:
    """The end of an unknown-reference message for an id registered under another version."""
    return (
        f" in the served version; it is registered under version {version!r}, whose embeddings this "
        "version does not compare with (stale): register it again to use it"
    )
