"""The PostgreSQL gallery store against a real PostgreSQL server: batches all or nothing, replicas
that follow each other (NOTIFY and the version check), concurrent conflicting inserts, a database
that is down at start, the schema and the file-to-PostgreSQL migration."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import psycopg
import pytest

from service.errors import UnknownReference
from service.gallery import FileStore, Gallery, GalleryUnavailable, ReferenceConflict
from service.gallery.postgres import PostgresStore
from service.gallery.schema import SCHEMA_VERSION, ensure_schema
from tests.helpers import ROOT, wait_for
from tests.support.postgres import PostgresServer
from vitapes_bundle.bundle import References, load_bundle

pytestmark = pytest.mark.postgres  # real PostgreSQL servers (tests/support/postgres.py)
DIM = 8


def vectors(n: int, seed: int = 0) -> np.ndarray:
    v = np.random.default_rng(seed).standard_normal((n, DIM)).astype(np.float32)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


BUNDLED = References(vectors(2, seed=99), np.array(["b0", "b1"]), np.array(["B", "B"]))


@pytest.fixture
def replicas(pg_url: str) -> Iterator[Callable[[], Gallery]]:
    """Galleries of one model over one database, as separate replicas would hold them."""
    made: list[Gallery] = []

    def make() -> Gallery:
        made.append(Gallery(BUNDLED, PostgresStore(pg_url, "m", "1", DIM, resync_s=0.5, retry_s=0.2)))
        return made[-1]

    yield make
    for g in made:
        g.close()


def runtime_ids(g: Gallery) -> list[str]:
    return [i["id"] for i in g.items() if i["source"] == "runtime"]


def test_replicas_follow_each_other_within_2_s(replicas: Callable[[], Gallery]) -> None:
    a, b = replicas(), replicas()
    a.add(["x1", "x2"], ["X", "X"], vectors(2, seed=1))
    assert runtime_ids(a) == ["x1", "x2"]  # the writer reads its own write before answering
    assert wait_for(lambda: runtime_ids(b) == ["x1", "x2"], 2.0), runtime_ids(b)
    found = b.search(vectors(2, seed=1)[:1], 1)[0][0]
    assert (found.id, found.label) == ("x1", "X")
    assert found.similarity == pytest.approx(1.0, abs=1e-5)
    b.delete("x1")
    assert wait_for(lambda: runtime_ids(a) == ["x2"], 2.0), runtime_ids(a)
    with pytest.raises(UnknownReference):
        a.delete("x1")
    c = replicas()  # a replica started later loads everything at start
    assert c.items() == a.items() == b.items()
    assert c.status()["status"] == "ok"


def test_a_batch_is_all_or_nothing(replicas: Callable[[], Gallery], pg_url: str) -> None:
    a = replicas()
    a.add(["x"], ["X"], vectors(1))
    with pytest.raises(ReferenceConflict, match="'x' is already registered"):
        a.add(["y", "x", "z"], ["Y", "X", "Z"], vectors(3, seed=2))
    with pytest.raises(ReferenceConflict, match="bundled"):
        a.add(["b0"], ["B"], vectors(1))
    with psycopg.connect(pg_url) as conn:
        assert [r[0] for r in conn.execute("SELECT id FROM vitapes_references ORDER BY id")] == ["x"]
    assert runtime_ids(a) == ["x"]


def test_concurrent_inserts_of_one_id_give_one_row(replicas: Callable[[], Gallery], pg_url: str) -> None:
    a, b = replicas(), replicas()
    outcomes: list[str] = []

    def register(g: Gallery, ref_id: str, start: threading.Barrier) -> None:
        start.wait()
        try:
            g.add([ref_id], ["L"], vectors(1))
            outcomes.append("ok")
        except ReferenceConflict:
            outcomes.append("conflict")

    for n in range(10):
        start = threading.Barrier(2)
        threads = [threading.Thread(target=register, args=(g, f"same{n}", start)) for g in (a, b)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
    assert sorted(outcomes) == ["conflict"] * 10 + ["ok"] * 10
    with psycopg.connect(pg_url) as conn:
        assert conn.execute("SELECT count(*), count(DISTINCT id) FROM vitapes_references").fetchone() == (10, 10)


def test_a_missed_notification_is_caught_by_the_version_check(replicas: Callable[[], Gallery], pg_url: str) -> None:
    a = replicas()
    a.add(["x"], ["X"], vectors(1))
    with psycopg.connect(pg_url) as conn:  # a change committed without NOTIFY, as if the notice were lost
        version = conn.execute("UPDATE vitapes_galleries SET version = version + 1 RETURNING version").fetchone()
        assert version is not None
        conn.execute(
            "INSERT INTO vitapes_references SELECT model_name, model_version, 'quiet', 'Q', embedding, %s "
            "FROM vitapes_references WHERE id = 'x'",
            (version[0],),
        )
    assert wait_for(lambda: runtime_ids(a) == ["x", "quiet"], 5.0), runtime_ids(a)


def test_database_down_at_start_then_back(own_pg: PostgresServer) -> None:
    g = Gallery(BUNDLED, PostgresStore(own_pg.url, "m", "1", DIM, resync_s=0.5, retry_s=0.2))
    try:
        assert g.status()["status"] == "degraded"
        assert g.search(BUNDLED.embeddings[:1], 1)[0][0].id == "b0"  # bundled references still match
        with pytest.raises(GalleryUnavailable, match="cannot be reached"):
            g.add(["x"], ["X"], vectors(1))
        with pytest.raises(GalleryUnavailable):
            g.require_writable()
        own_pg.start()
        assert wait_for(lambda: g.status()["status"] == "ok", 10.0), g.status()
        g.add(["x"], ["X"], vectors(1))
        assert runtime_ids(g) == ["x"]
    finally:
        g.close()


def test_schema_is_versioned_and_idempotent(pg_url: str) -> None:
    versions: list[int] = []

    def init() -> None:
        with psycopg.connect(pg_url, autocommit=True) as conn:
            versions.append(ensure_schema(conn))

    threads = [threading.Thread(target=init) for _ in range(4)]  # replicas starting together
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    init()
    assert versions == [SCHEMA_VERSION] * 5
    with psycopg.connect(pg_url) as conn:
        assert conn.execute("SELECT version FROM vitapes_schema").fetchall() == [(SCHEMA_VERSION,)]
        conn.execute("UPDATE vitapes_schema SET version = %s", (SCHEMA_VERSION + 1,))
        conn.commit()
    with psycopg.connect(pg_url, autocommit=True) as conn, pytest.raises(GalleryUnavailable, match="newer"):
        ensure_schema(conn)


def test_migrate_a_file_gallery_into_postgres(pg_url: str, shipped_bundle: Path, tmp_path: Path) -> None:
    bundle = load_bundle(shipped_bundle)
    dim = bundle.references.embeddings.shape[1]
    store = FileStore(tmp_path, bundle.name, dim)
    store.start(lambda: None)
    emb = np.random.default_rng(5).standard_normal((3, dim)).astype(np.float32)
    store.insert(["f/1", "f/2", "f/3"], ["A", "B", "C"], emb / np.linalg.norm(emb, axis=1, keepdims=True))
    cmd = [
        sys.executable,
        "-m",
        "service.gallery",
        "--url",
        pg_url,
        "migrate",
        "--model-dir",
        str(shipped_bundle),
        "--data-dir",
        str(tmp_path),
    ]
    first = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120, check=True)
    assert json.loads(first.stdout)["added"] == 3
    again = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120, check=True)
    assert json.loads(again.stdout)["already_there"] == 3  # running it twice is harmless
    g = Gallery(bundle.references, PostgresStore(pg_url, bundle.name, bundle.manifest.version, dim))
    try:
        assert runtime_ids(g) == ["f/1", "f/2", "f/3"]
        assert g.search(store.runtime().embeddings[1:2], 1)[0][0].id == "f/2"
    finally:
        g.close()


def test_each_version_keeps_its_own_references_and_lists_the_others(pg_url: str) -> None:
    old = Gallery(BUNDLED, PostgresStore(pg_url, "versioned", "1.0.0", DIM, resync_s=0.5, retry_s=0.2))
    try:
        old.add(["v1", "v2"], ["V", "V"], vectors(2, seed=7))
    finally:
        old.close()
    new = Gallery(BUNDLED, PostgresStore(pg_url, "versioned", "1.1.0", DIM, resync_s=0.5, retry_s=0.2))
    try:
        assert runtime_ids(new) == []  # never compared with the old version's embeddings
        assert new.status()["stale_references"] == {"1.0.0": 2}
        with pytest.raises(UnknownReference, match="registered under version '1.0.0'.*register it again"):
            new.delete("v1")
        new.add(["v1"], ["V"], vectors(1, seed=7))
        assert runtime_ids(new) == ["v1"]
    finally:
        new.close()
