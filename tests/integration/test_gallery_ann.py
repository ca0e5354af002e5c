"""pgvector's HNSW index for big galleries, against real PostgreSQL servers: PostgreSQL 16 with
pgvector (pgserver's bundled build) and Debian's PostgreSQL 15, which has no pgvector.

The HNSW path agrees with the exact search (same top-1, recall@10 >= 0.95 on clustered data), the
threshold switches between them, setting the index up is idempotent (and fills rows stored
before pgvector was there, and replaces an index of another type), searches run side by side on
the pool's connections, and without pgvector the search stays exact with the reason reported.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import psycopg
import pytest

from service.gallery import Gallery
from service.gallery.ann import index_name, index_type, prepare
from service.gallery.pools import FIGURES
from service.gallery.postgres import PostgresStore
from service.gallery.schema import SCHEMA_VERSION, ensure_schema
from service.settings import Settings
from tests.helpers import wait_for
from tests.integration.conftest import running_app
from tests.support.postgres import PostgresServer
from vitapes_bundle.bundle import References

pytestmark = pytest.mark.postgres  # real PostgreSQL servers (tests/support/postgres.py)
DIM = 384  # the shipped model's width: the index is built for it
KEY = ("m", "1")


def unit(x: np.ndarray) -> np.ndarray:
    out: np.ndarray = (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)
    return out


def clustered(n_clusters: int, per_cluster: int, seed: int = 0) -> np.ndarray:
    """(n_clusters * per_cluster, DIM): references around cluster centres, like objects of a class."""
    rng = np.random.default_rng(seed)
    centres = unit(rng.standard_normal((n_clusters, DIM)))
    noise = rng.standard_normal((n_clusters, per_cluster, DIM)) * 0.06  # within a cluster: cosine ~0.4
    return unit((centres[:, None, :] + noise).reshape(-1, DIM))


def near(refs: np.ndarray, n: int, seed: int = 1) -> np.ndarray:
    """n queries, each a reference seen again with a little noise (cosine ~0.9 to it)."""
    rng = np.random.default_rng(seed)
    picked = refs[rng.choice(len(refs), n, replace=False)]
    return unit(picked + rng.standard_normal(picked.shape) * 0.025)


BUNDLED = References(
    unit(np.random.default_rng(99).standard_normal((2, DIM))), np.array(["b0", "b1"]), np.array(["B", "B"])
)


@pytest.fixture
def galleries() -> Iterator[Callable[..., Gallery]]:
    made: list[Gallery] = []

    def make(url: str, ann_threshold: int) -> Gallery:
        made.append(Gallery(BUNDLED, PostgresStore(url, *KEY, DIM, resync_s=0.5, retry_s=0.2), ann_threshold))
        return made[-1]

    yield make
    for g in made:
        g.close()


def add(g: Gallery, refs: np.ndarray, start: int = 0) -> None:
    """Register refs as r<start>..., in batches of 200 as clients would (each row also enters the
    HNSW index inside its transaction, which has 10 s)."""
    for at in range(0, len(refs), 200):
        n = start + at
        block = refs[at : at + 200]
        g.add([f"r{i}" for i in range(n, n + len(block))], [f"L{i // 60}" for i in range(n, n + len(block))], block)


def index_scans(url: str) -> int:
    """How often the gallery's HNSW index was scanned (PostgreSQL's statistics: a connection's
    counts arrive when it ends, or up to 10 s after it goes idle)."""
    with psycopg.connect(url, autocommit=True) as conn:
        row = conn.execute(
            "SELECT idx_scan FROM pg_stat_user_indexes WHERE indexrelname = %s", (index_name(KEY),)
        ).fetchone()
    return int(row[0]) if row else 0


def search_connections(url: str) -> int:
    """Connections the galleries opened to search the index (named in pg_stat_activity)."""
    with psycopg.connect(url, autocommit=True) as conn:
        row = conn.execute(
            "SELECT count(*) FROM pg_stat_activity WHERE application_name = "
            "'vitapes-gallery-search' AND datname = current_database()"
        ).fetchone()
    return int(row[0]) if row else 0


def searches_waiting_on_a_lock(conn: psycopg.Connection[Any]) -> int:
    """Search connections of this database whose statement is in flight, blocked on a lock."""
    row = conn.execute(
        "SELECT count(*) FROM pg_stat_activity WHERE application_name = 'vitapes-gallery-search' "
        "AND datname = current_database() AND state = 'active' AND wait_event_type = 'Lock'"
    ).fetchone()
    return int(row[0]) if row else 0


def index_opclass(url: str) -> str | None:
    """The operator class the gallery's HNSW index was built with (which type it holds)."""
    with psycopg.connect(url, autocommit=True) as conn:
        row = conn.execute(
            "SELECT o.opcname FROM pg_index i JOIN pg_class c ON c.oid = i.indexrelid "
            "JOIN pg_opclass o ON o.oid = i.indclass[0] WHERE c.relname = %s",
            (index_name(KEY),),
        ).fetchone()
    return str(row[0]) if row else None


def test_hnsw_agrees_with_exact_search(galleries: Callable[..., Gallery], pgvector_url: str) -> None:
    refs = clustered(40, 60)  # 2400 references
    indexed = galleries(pgvector_url, 1)
    add(indexed, refs)
    exact = galleries(pgvector_url, 10**9)  # a replica of the same gallery that searches in memory
    assert wait_for(lambda: len(exact) == len(refs) + 2, 5.0), len(exact)
    status = indexed.status()
    assert (status["search"], status["ann"]["available"]) == ("hnsw", True), status
    assert status["ann"]["detail"].startswith("pgvector 0.")
    assert exact.status()["search"] == "exact"

    queries = near(refs, 50)
    got, want = indexed.search(queries, 10), exact.search(queries, 10)
    assert [r[0].id for r in got] == [r[0].id for r in want]
    recall = np.mean([len({m.id for m in g} & {m.id for m in w}) / 10 for g, w in zip(got, want, strict=True)])
    assert recall >= 0.95, recall
    for g, w in zip(got, want, strict=True):
        assert [m.similarity for m in g] == sorted((m.similarity for m in g), reverse=True)
        assert g[0].similarity == pytest.approx(w[0].similarity, abs=1e-5)
        assert g[0].label == w[0].label

    # Bundled references are searched in memory and merged with the index's answer.
    top = indexed.search(BUNDLED.embeddings[1:2], 3)[0]
    assert top[0].id == "b1"
    assert top[0].similarity == pytest.approx(1.0, abs=1e-5)
    assert len(top) == 3
    indexed.close()  # its search connection ends and reports its statistics
    assert wait_for(lambda: index_scans(pgvector_url) == 51, 5.0), index_scans(pgvector_url)  # one per query


def test_the_threshold_switches_between_exact_and_hnsw(galleries: Callable[..., Gallery], pgvector_url: str) -> None:
    refs = clustered(4, 30, seed=3)  # 120
    g = galleries(pgvector_url, 100)
    add(g, refs[:99])
    assert g.status()["search"] == "exact"
    exact_answer = g.search(refs[:5], 3)
    assert search_connections(pgvector_url) == 0  # below the threshold the database is not asked

    add(g, refs[99:100], start=99)
    assert g.status()["search"] == "hnsw"
    assert [[m.id for m in r] for r in g.search(refs[:5], 3)] == [[m.id for m in r] for r in exact_answer]
    assert search_connections(pgvector_url) == 1

    g.delete("r0")
    assert g.status()["search"] == "exact"
    assert g.search(refs[:1], 1)[0][0].id != "r0"
    g.close()
    assert wait_for(lambda: index_scans(pgvector_url) == 5, 5.0), index_scans(pgvector_url)


def test_index_setup_is_idempotent_and_fills_rows_stored_before(
    galleries: Callable[..., Gallery], pgvector_url: str
) -> None:
    refs = clustered(5, 40, seed=4)  # 200
    first = galleries(pgvector_url, 1)
    add(first, refs)
    with psycopg.connect(pgvector_url, autocommit=True) as conn:  # as if stored before pgvector was there
        conn.execute("UPDATE vitapes_references SET embedding_vec = NULL")
        conn.execute("UPDATE vitapes_galleries SET ann = false")

    started: list[Gallery] = []
    threads = [threading.Thread(target=lambda: started.append(galleries(pgvector_url, 1))) for _ in range(3)]
    for t in threads:  # replicas starting together take turns on the advisory lock
        t.start()
    for t in threads:
        t.join(60)
    assert len(started) == 3
    with psycopg.connect(pgvector_url, autocommit=True) as conn:
        assert ensure_schema(conn) == SCHEMA_VERSION == 2
        again = prepare(conn, KEY, DIM)
        assert again.available, again
        indexes = conn.execute(
            "SELECT indexname FROM pg_indexes WHERE tablename = 'vitapes_references' AND indexdef LIKE '%hnsw%'"
        ).fetchall()
        assert indexes == [(index_name(KEY),)]
        assert conn.execute(
            "SELECT count(*) FROM pg_attribute WHERE attrelid = 'vitapes_references'::regclass "
            "AND attname = 'embedding_vec'"
        ).fetchone() == (1,)
        assert conn.execute("SELECT count(*) FROM vitapes_references WHERE embedding_vec IS NULL").fetchone() == (0,)
        assert conn.execute("SELECT ann FROM vitapes_galleries").fetchall() == [(True,)]
    queries = near(refs, 20, seed=5)
    assert [r[0].id for r in started[0].search(queries, 1)] == [r[0].id for r in first.search(queries, 1)]
    add(started[1], refs[:3] * -1, start=1000)  # written after the set-up: stored with its vector
    with psycopg.connect(pgvector_url, autocommit=True) as conn:
        assert conn.execute("SELECT count(*) FROM vitapes_references WHERE embedding_vec IS NULL").fetchone() == (0,)


def test_an_index_of_another_type_is_rebuilt(galleries: Callable[..., Gallery], pgvector_url: str) -> None:
    refs = clustered(4, 25, seed=10)
    add(galleries(pgvector_url, 1), refs)
    with psycopg.connect(pgvector_url, autocommit=True) as conn:
        version = conn.execute("SELECT extversion FROM pg_extension WHERE extname = 'vector'").fetchone()
        assert version is not None
        wanted = f"{index_type(version[0])}_cosine_ops"  # halfvec from pgvector 0.7, else vector
        assert index_opclass(pgvector_url) == wanted
        # As a replica of another pgvector (or another release) might have left it: same name, other class.
        conn.execute(f"DROP INDEX {index_name(KEY)}")
        conn.execute(
            f"CREATE INDEX {index_name(KEY)} ON vitapes_references USING hnsw "
            f"((embedding_vec::vector({DIM})) vector_l2_ops) WHERE model_name = 'm' AND model_version = '1'"
        )
    again = galleries(pgvector_url, 1)  # the next replica to start sets it right
    assert index_opclass(pgvector_url) == wanted
    assert again.status()["ann"]["available"]
    assert f"({index_type(version[0])}, cosine)" in again.status()["ann"]["detail"]
    assert [r[0].id for r in again.search(refs[[5, 70]], 1)] == ["r5", "r70"]


def test_the_index_type_follows_the_pgvector_version() -> None:
    assert [index_type(v) for v in ("0.5.0", "0.6.2", "0.7.0", "0.8.1", "1.0.0")] == [
        "vector",
        "vector",
        "halfvec",
        "halfvec",
        "halfvec",
    ]


def test_searches_run_side_by_side_in_one_round_trip_each(pgvector_url: str) -> None:
    refs = clustered(4, 30, seed=8)
    # A long search budget: the searches wait on a lock this test holds until it has seen both.
    store = PostgresStore(pgvector_url, *KEY, DIM, resync_s=0.5, retry_s=0.2, ann_timeout_s=60.0)
    g = Gallery(BUNDLED, store, 1)
    try:
        add(g, refs)
        queries = near(refs, 6, seed=9)
        want = store.nearest(queries, 3)
        assert want is not None
        pool = store.status()["pools"]["searches"]
        assert set(pool) == set(FIGURES)
        assert pool["requests_num"] == 1  # six query rows, one connection, one statement
        answers: dict[int, list[Any] | None] = {}
        start = threading.Barrier(2)

        def search(half: int) -> None:
            start.wait()
            answers[half] = store.nearest(queries[half * 3 : half * 3 + 3], 3)

        threads = [threading.Thread(target=search, args=(half,)) for half in (0, 1)]
        with psycopg.connect(pgvector_url) as holder, psycopg.connect(pgvector_url, autocommit=True) as watch:
            holder.execute("LOCK TABLE vitapes_references IN ACCESS EXCLUSIVE MODE")  # held until rollback
            try:
                for t in threads:
                    t.start()
                # Both statements in flight at once, each on a connection of its own.
                assert wait_for(lambda: searches_waiting_on_a_lock(watch) == 2, 60.0), searches_waiting_on_a_lock(watch)
            finally:
                holder.rollback()
        for t in threads:
            t.join(60)
        assert answers == {0: want[:3], 1: want[3:]}
        pool = store.status()["pools"]["searches"]
        assert pool["requests_num"] == 3
        assert pool["connections_num"] >= 2
        assert pool["requests_waiting"] == 0
    finally:
        g.close()


def test_without_pgvector_search_stays_exact_and_says_why(
    galleries: Callable[..., Gallery], pg_url: str, caplog: pytest.LogCaptureFixture
) -> None:
    refs = clustered(4, 25, seed=6)
    with caplog.at_level(logging.WARNING, logger="service.gallery.postgres"):
        g = galleries(pg_url, 1)
        add(g, refs)
        g.delete("r1")
    status = g.status()
    assert (status["status"], status["search"], status["ann"]["available"]) == ("ok", "exact", False), status
    assert "no pgvector" in status["ann"]["detail"]
    said = [r.getMessage() for r in caplog.records if "no approximate index" in r.getMessage()]
    assert len(said) == 1, said  # once, not on every connection
    assert [r[0].id for r in g.search(refs[[0, 50, 99]], 1)] == ["r0", "r50", "r99"]
    assert g.status()["pools"]["searches"]["requests_num"] == 0  # the database was never asked
    with psycopg.connect(pg_url) as conn:  # the schema is there, with no vector column
        assert conn.execute("SELECT version FROM vitapes_schema").fetchone() == (SCHEMA_VERSION,)
        assert conn.execute(
            "SELECT count(*) FROM pg_attribute WHERE attrelid = 'vitapes_references'::regclass "
            "AND attname = 'embedding_vec'"
        ).fetchone() == (0,)


def test_a_database_gone_falls_back_to_exact_search(own_pgvector: PostgresServer) -> None:
    own_pgvector.start()
    refs = clustered(4, 25, seed=7)
    store = PostgresStore(own_pgvector.url, *KEY, DIM, resync_s=0.3, retry_s=0.2)
    g = Gallery(BUNDLED, store, 1)
    try:
        add(g, refs)
        assert g.status()["search"] == "hnsw"
        own_pgvector.stop("immediate")
        # The first search may still find the database gone; every answer is the exact one.
        for _ in range(3):
            assert [r[0].id for r in g.search(refs[[3, 60]], 1)] == ["r3", "r60"]
        assert wait_for(lambda: g.status()["status"] == "degraded", 10.0), g.status()
        assert g.status()["search"] == "exact"
        own_pgvector.start()
        assert wait_for(lambda: g.status()["search"] == "hnsw", 10.0), g.status()
        assert [r[0].id for r in g.search(refs[[3, 60]], 1)] == ["r3", "r60"]
        # The pools replaced the connections the crash killed: the index answers, writes land.
        found = store.nearest(refs[[3, 60]], 1)
        assert found is not None, store.status()["pools"]
        assert [r[0].id for r in found] == ["r3", "r60"]
        add(g, -refs[:1], start=500)
        assert [r[0].id for r in g.search(-refs[:1], 1)] == ["r500"]
    finally:
        g.close()


@pytest.mark.parametrize(
    ("database", "search", "available"), [("pgvector_url", "hnsw", True), ("pg_url", "exact", False)]
)
async def test_the_service_reports_its_search(
    settings_for: Callable[..., Settings],
    pair_json: dict[str, str],
    request: pytest.FixtureRequest,
    database: str,
    search: str,
    available: bool,
) -> None:
    url = request.getfixturevalue(database)
    async with running_app(settings_for(gallery_url=url, gallery_ann_threshold=1)) as (client, _):
        r = await client.post("/references", json={"items": [{"id": "lab/cup", "label": "cup", **pair_json}]})
        assert r.status_code == 201, r.text
        ready = (await client.get("/health/ready")).json()["detail"]["gallery"]
        stats = (await client.get("/stats")).json()["gallery"]
        for gallery in (ready, stats):
            assert (gallery["search"], gallery["ann"]["available"], gallery["ann_threshold"]) == (search, available, 1)
            assert set(gallery["pools"]) == {"writes", "searches"}
            assert set(gallery["pools"]["writes"]) == set(FIGURES)
        assert stats["pools"]["writes"]["requests_num"] == 1  # the registration
        assert stats["pools"]["writes"]["pool_size"] == 1
        if not available:
            assert "no pgvector" in stats["ann"]["detail"]
        r = await client.post("/predict", json={"pairs": [pair_json], "matches": 1})
        assert r.status_code == 200, r.text
        match = r.json()["results"][0]["matches"][0]
        assert match["id"] == "lab/cup"
        assert match["similarity"] == pytest.approx(1.0, abs=1e-4)
        searched = (await client.get("/stats")).json()["gallery"]["pools"]["searches"]
        assert searched["requests_num"] == (1 if available else 0)
