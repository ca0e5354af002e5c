"""The zero-shot gallery and its stores: the embedded file (default) or PostgreSQL (shared by replicas)."""

from __future__ import annotations

from service.gallery.file_store import FileStore, write_npz_atomic
from service.gallery.gallery import Gallery
from service.gallery.search import Match
from service.gallery.store import GalleryUnavailable, ReferenceConflict, Store
from service.settings import Settings
from vitapes_bundle.bundle import Bundle

__all__ = [
    "FileStore",
    "Gallery",
    "GalleryUnavailable",
    "Match",
    "ReferenceConflict",
    "Store",
    "open_gallery",
    "write_npz_atomic",
]


def open_store(settings: Settings, bundle: Bundle) -> Store:
    dim = int(bundle.references.embeddings.shape[1])
    if settings.gallery_url is None:
        return FileStore(settings.data_dir, bundle.name, dim, bundle.manifest.version)
    from service.gallery.postgres import PostgresStore  # psycopg is needed only for this backend

    return PostgresStore(
        settings.gallery_url.get_secret_value(),
        bundle.name,
        bundle.manifest.version,
        dim,
        resync_s=settings.gallery_resync_s,
        ann_ef_search=settings.gallery_ann_ef_search,
    )


def open_gallery(settings: Settings, bundle: Bundle) -> Gallery:
    return Gallery(bundle.references, open_store(settings, bundle), settings.gallery_ann_threshold)
