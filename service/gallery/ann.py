"""pgvector's HNSW index on the shared gallery: nearest references found by the database.

The exact search is one matrix product per query, linear in the gallery's size (1M references:
~170 ms a query). When the database has the `vector` extension (pgvector >= 0.5, which has HNSW),
each gallery gets a `vector` copy of its embeddings and a partial HNSW index of its own, and
`Searcher` asks `ORDER BY embedding_vec::vector(D) <=> q LIMIT k` (cosine distance; the rows are
L2-normalised, so similarity = 1 - distance). The bytea column stays the source of truth, so a
database without pgvector, or a replica that cannot use it, keeps the exact search in memory.

`prepare` is idempotent and runs on each replica's first connection, in one transaction:
CREATE EXTENSION IF NOT EXISTS vector, add the column, lock the gallery's row and mark it `ann`
(waiting for writers in flight), fill the vector of rows stored without one, build the index.
Writers read `ann` in the row they lock for every write and then store the vector with the row,
so no row committed after the mark lacks one.
"""

from __future__ import annotations

import hashlib
import logging
import struct
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import psycopg
from psycopg import sql
from psycopg.adapt import Dumper
from psycopg.pq import Format
from psycopg.types import TypeInfo

from service.gallery.search import Match

__all__ = ["MIN_PGVECTOR", "UNCHECKED", "AnnStatus", "Searcher", "Vector", "index_name", "prepare", "register_vector"]

logger = logging.getLogger(__name__)

MIN_PGVECTOR = (0, 5, 0)  # HNSW arrived in pgvector 0.5.0
_LOCK_KEY = 0x56495442  # pg_advisory_xact_lock key: one index set-up at a time across replicas
_FILL_ROWS = 5000  # rows given their vector per statement when filling a gallery stored before
_SEARCH_TIMEOUT_MS = 1000  # a slower answer falls back to the exact search in memory
_HEADER = struct.Struct(">HH")  # pgvector's binary format: dimension, unused, then big-endian float4


@dataclass(frozen=True)
class AnnStatus:
    available: bool
    detail: str  # "pgvector 0.6.2, HNSW index vitapes_ann_..." or why there is no index

    def as_dict(self) -> dict[str, Any]:
        return {"available": self.available, "detail": self.detail}


UNCHECKED = AnnStatus(False, "not checked yet: no connection to the database so far")


class _Unavailable(Exception):
    """No approximate index for this gallery; the message says why and what would fix it."""


class Vector:
    """One (D,) embedding sent as pgvector's `vector` (binary), once a connection is registered."""

    __slots__ = ("values",)

    def __init__(self, values: np.ndarray) -> None:
        self.values = values


class _VectorDumper(Dumper):
    format = Format.BINARY

    def dump(self, obj: Vector) -> bytes:
        return _HEADER.pack(len(obj.values), 0) + np.asarray(obj.values, ">f4").tobytes()


def register_vector(conn: psycopg.Connection[Any]) -> bool:
    """Teach this connection to send `Vector`s; False when the database has no `vector` type."""
    if conn.adapters.types.get("vector") is not None:
        return True
    info = TypeInfo.fetch(conn, "vector")
    if info is None:
        return False
    info.register(conn)
    conn.adapters.register_dumper(Vector, type("VectorDumper", (_VectorDumper,), {"oid": info.oid}))
    return True


def index_name(key: tuple[str, str]) -> str:
    """The gallery's index: one per (model name, version), named by a hash (identifiers max 63 bytes)."""
    return "vitapes_ann_" + hashlib.sha256("\0".join(key).encode()).hexdigest()[:20]


def _gallery(key: tuple[str, str]) -> sql.Composable:
    """The partial index's predicate. Written with literals, also in the search, so that the planner
    can prove the index applies (a bound parameter would not let a generic plan use it)."""
    return sql.SQL("model_name = {} AND model_version = {}").format(sql.Literal(key[0]), sql.Literal(key[1]))


def _vector_expr(dim: int) -> sql.Composable:
    # The column has no fixed width (galleries of several models share the table); the index and
    # the search cast to this gallery's width.
    return sql.SQL("embedding_vec::vector({})").format(sql.Literal(dim))


def prepare(conn: psycopg.Connection[Any], key: tuple[str, str], dim: int) -> AnnStatus:
    """Set up the gallery's HNSW index if the database can have one (idempotent); say which."""
    name = index_name(key)
    try:
        with conn.transaction():
            conn.execute("SET LOCAL statement_timeout = 0")  # filling and indexing a big gallery takes minutes
            conn.execute("SELECT pg_advisory_xact_lock(%s)", (_LOCK_KEY,))
            version = _create_extension(conn)
            column_added = _add_column(conn)
            was_marked = _mark_gallery(conn, key, dim)
            # Once marked, every writer stores the vector: only a gallery marked now (or a column
            # re-made empty, as DROP EXTENSION ... CASCADE leaves it) has rows to fill.
            filled = _fill_vectors(conn, key, dim) if column_added or not was_marked else 0
            conn.execute(
                sql.SQL(
                    "CREATE INDEX IF NOT EXISTS {} ON vitapes_references USING hnsw (({}) vector_cosine_ops) WHERE {}"
                ).format(sql.Identifier(name), _vector_expr(dim), _gallery(key))
            )
            if filled:
                conn.execute("ANALYZE vitapes_references")  # the planner's view of the gallery's size
    except _Unavailable as exc:
        return AnnStatus(False, str(exc))
    except psycopg.OperationalError:  # the connection failed: the caller's reconnect handles it
        raise
    except psycopg.DatabaseError as exc:  # a refusal of the database must not take the gallery down
        logger.exception("gallery %s %s: setting up the HNSW index failed", *key)
        return AnnStatus(False, f"setting up the HNSW index failed: {str(exc).strip().splitlines()[0]}")
    if filled:
        logger.info("gallery %s %s: gave %d stored references their pgvector copy", *key, filled)
    return AnnStatus(True, f"pgvector {version}, HNSW index {name} (cosine)")


def _create_extension(conn: psycopg.Connection[Any]) -> str:
    """CREATE EXTENSION IF NOT EXISTS vector; its version, or _Unavailable with the reason."""
    row = conn.execute("SELECT installed_version FROM pg_available_extensions WHERE name = 'vector'").fetchone()
    if row is None:
        raise _Unavailable(
            "the database server has no pgvector (extension 'vector' is not installed "
            "there); use a server with pgvector >= 0.5 for the HNSW index"
        )
    if row[0] is None:
        try:
            with conn.transaction():  # a savepoint: a refusal must not abort the outer transaction
                conn.execute("CREATE EXTENSION IF NOT EXISTS vector")
        except psycopg.errors.InsufficientPrivilege:
            raise _Unavailable(
                "this database user may not CREATE EXTENSION vector; run it once as a superuser (or the database owner)"
            ) from None
    found = conn.execute("SELECT extversion FROM pg_extension WHERE extname = 'vector'").fetchone()
    assert found is not None  # created just above
    version = str(found[0])
    if _version_tuple(version) < MIN_PGVECTOR:
        raise _Unavailable(f"pgvector {version} has no HNSW index (0.5.0 added it); ALTER EXTENSION vector UPDATE")
    if not register_vector(conn):
        raise _Unavailable("the vector type is not on this connection's search_path")
    return version


def _version_tuple(version: str) -> tuple[int, ...]:
    return tuple(int(part) for part in version.split(".") if part.isdigit())


def _add_column(conn: psycopg.Connection[Any]) -> bool:
    """Add the `vector` copy of the embeddings; True if it was not there before."""
    there = conn.execute(
        "SELECT 1 FROM pg_attribute WHERE attrelid = 'vitapes_references'::regclass "
        "AND attname = 'embedding_vec' AND NOT attisdropped"
    ).fetchone()
    if there is None:
        conn.execute("ALTER TABLE vitapes_references ADD COLUMN embedding_vec vector")
    return there is None


def _mark_gallery(conn: psycopg.Connection[Any], key: tuple[str, str], dim: int) -> bool:
    """Mark the gallery `ann`; True if it already was. The row lock waits for its writers in
    flight and holds off new ones until this transaction commits."""
    conn.execute(
        "INSERT INTO vitapes_galleries (model_name, model_version, dim) VALUES (%s, %s, %s) ON CONFLICT DO NOTHING",
        (*key, dim),
    )
    row = conn.execute(
        "SELECT dim, ann FROM vitapes_galleries WHERE model_name = %s AND model_version = %s FOR UPDATE", key
    ).fetchone()
    assert row is not None  # inserted just above
    if int(row[0]) != dim:
        raise _Unavailable(f"the database's gallery holds {row[0]}-d embeddings, this model makes {dim}-d ones")
    if not row[1]:
        conn.execute("UPDATE vitapes_galleries SET ann = true WHERE model_name = %s AND model_version = %s", key)
    return bool(row[1])


def _fill_vectors(conn: psycopg.Connection[Any], key: tuple[str, str], dim: int) -> int:
    """Give every row of the gallery stored without a vector (before pgvector was there) its copy."""
    # In id order from where the last batch ended (the primary key's order): one pass over the rows.
    select = sql.SQL(
        "SELECT id, embedding FROM vitapes_references WHERE {} AND id > %s AND embedding_vec IS NULL "
        "ORDER BY id LIMIT {}"
    ).format(_gallery(key), sql.Literal(_FILL_ROWS))
    update = sql.SQL(
        "UPDATE vitapes_references r SET embedding_vec = t.v FROM unnest(%s::text[], %b::vector[]) "
        "AS t(i, v) WHERE r.id = t.i AND {}"
    ).format(_gallery(key))
    filled, last = 0, ""
    while rows := conn.execute(select, (last,)).fetchall():
        emb = np.frombuffer(b"".join(r[1] for r in rows), "<f4").reshape(len(rows), dim)
        conn.execute(update, ([r[0] for r in rows], [Vector(e) for e in emb]))
        filled, last = filled + len(rows), rows[-1][0]
    return filled


class Searcher:
    """The k nearest run-time references of one gallery through its HNSW index, on a connection
    of its own (opened on first use, dropped on any error). Searches take turns on it."""

    def __init__(
        self, connect: Callable[[], psycopg.Connection[Any]], key: tuple[str, str], dim: int, ef_search: int
    ) -> None:
        if ef_search < 1:
            raise ValueError("ef_search must be >= 1")
        self._connect, self._ef_search = connect, ef_search
        distance = sql.SQL("{} <=> %b").format(_vector_expr(dim))
        self._query = sql.SQL(
            "SELECT id, label, 1 - d FROM (SELECT id, label, {} AS d FROM vitapes_references "
            "WHERE {} ORDER BY d LIMIT %s) AS nearest"
        ).format(distance, _gallery(key))
        self._lock = threading.Lock()
        self._conn: psycopg.Connection[Any] | None = None
        self._ef_set = 0  # the hnsw.ef_search this connection has

    def search(self, queries: np.ndarray, k: int) -> list[list[Match]]:
        """(B, D) L2-normalised -> for each row the k nearest run-time references, best first.
        Raises psycopg.Error when the database fails; the caller searches exactly instead."""
        with self._lock:
            try:
                conn = self._connection(k)
                return [
                    [
                        Match(str(i), str(lab), float(s))
                        for i, lab, s in conn.execute(self._query, (Vector(q), k)).fetchall()
                    ]
                    for q in queries
                ]
            except BaseException:
                self.close_unlocked()
                raise

    def _connection(self, k: int) -> psycopg.Connection[Any]:
        if self._conn is None or self._conn.closed:
            conn = self._connect()
            try:
                if not register_vector(conn):
                    raise psycopg.errors.UndefinedObject("the database has no vector type")
                conn.execute(f"SET statement_timeout = {_SEARCH_TIMEOUT_MS}")
                # Above the threshold the index is what was asked for. Without these the planner may
                # pick a scan of the gallery's rows and a sort (exact, and linear in N) wherever its
                # statistics say the gallery is small, e.g. before ANALYZE has seen a bulk load.
                conn.execute("SET enable_seqscan = off")
                conn.execute("SET enable_sort = off")
            except BaseException:
                conn.close()
                raise
            self._conn, self._ef_set = conn, 0
        # HNSW returns at most ef_search rows, so it must be at least k.
        ef = max(self._ef_search, k)
        if ef != self._ef_set:
            self._conn.execute("SELECT set_config('hnsw.ef_search', %s, false)", (str(ef),))
            self._ef_set = ef
        return self._conn

    def close_unlocked(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def close(self) -> None:
        with self._lock:
            self.close_unlocked()
