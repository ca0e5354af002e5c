"""The PostgreSQL schema of the shared gallery: created on first use, versioned, migrated in order.

`vitapes_galleries` has one row per (model name, model version) with a counter that every write
bumps inside its transaction. The row lock this takes serialises the writers of one gallery, so
versions commit in order and a replica can ask for "every change after the version I hold":
rows carry the version that wrote them, deleted ids leave a tombstone with the deleting version.

Version 2 adds `vitapes_galleries.ann`: the gallery has pgvector's HNSW index, and its writers
store a `vector` copy of each embedding (ann.py; the column and the index exist only where the
database has pgvector). A version-1 service, which would leave that copy out, refuses the schema.
"""

from __future__ import annotations

import logging
from typing import Any

from service.gallery.store import GalleryUnavailable

__all__ = ["SCHEMA_VERSION", "ensure_schema"]

logger = logging.getLogger(__name__)

SCHEMA_VERSION = 2
_LOCK_KEY = 0x56495441  # pg_advisory_xact_lock key: one schema change at a time across replicas

_MIGRATIONS: dict[int, list[str]] = {
    1: [
        """CREATE TABLE vitapes_galleries (
               model_name text NOT NULL, model_version text NOT NULL,
               dim integer NOT NULL CHECK (dim > 0), version bigint NOT NULL DEFAULT 0,
               PRIMARY KEY (model_name, model_version))""",
        """CREATE TABLE vitapes_references (
               model_name text NOT NULL, model_version text NOT NULL, id text NOT NULL,
               label text NOT NULL, embedding bytea NOT NULL, version bigint NOT NULL,
               PRIMARY KEY (model_name, model_version, id),
               FOREIGN KEY (model_name, model_version) REFERENCES vitapes_galleries)""",
        "CREATE INDEX vitapes_references_by_version ON vitapes_references (model_name, model_version, version)",
        """CREATE TABLE vitapes_deletions (
               model_name text NOT NULL, model_version text NOT NULL, id text NOT NULL,
               version bigint NOT NULL, PRIMARY KEY (model_name, model_version, id))""",
    ],
    2: ["ALTER TABLE vitapes_galleries ADD COLUMN ann boolean NOT NULL DEFAULT false"],
}


def ensure_schema(conn: Any) -> int:
    """Bring the database to SCHEMA_VERSION (idempotent, safe with concurrent callers); return it."""
    with conn.transaction():
        conn.execute("SELECT pg_advisory_xact_lock(%s)", (_LOCK_KEY,))
        conn.execute(
            "CREATE TABLE IF NOT EXISTS vitapes_schema (one boolean PRIMARY KEY DEFAULT true CHECK (one), "
            "version integer NOT NULL)"
        )
        row = conn.execute("SELECT version FROM vitapes_schema").fetchone()
        current = int(row[0]) if row else 0
        if current > SCHEMA_VERSION:
            raise GalleryUnavailable(
                f"the gallery database has schema version {current}, newer than this "
                f"service's {SCHEMA_VERSION}; upgrade the service"
            )
        for version in range(current + 1, SCHEMA_VERSION + 1):
            logger.info("gallery schema: migrating to version %d", version)
            for statement in _MIGRATIONS[version]:
                conn.execute(statement)
        conn.execute(
            "INSERT INTO vitapes_schema (version) VALUES (%s) ON CONFLICT (one) DO UPDATE SET "
            "version = EXCLUDED.version",
            (SCHEMA_VERSION,),
        )
    return SCHEMA_VERSION
