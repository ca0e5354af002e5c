"""The shared PostgreSQL gallery through real service processes over real HTTP, against a real
PostgreSQL server: the database down at start and mid-run, kill -9 of a replica inside a write,
and two replicas that see each other's changes."""

from __future__ import annotations

import base64
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import httpx
import psycopg
import pytest

from tests.helpers import ServerProcess, wait_for, wait_until
from tests.support.postgres import PostgresServer

pytestmark = pytest.mark.postgres  # real PostgreSQL servers (tests/support/postgres.py)
KEY = "k"
AUTH = {"Authorization": f"Bearer {KEY}"}
Pair = tuple[bytes, bytes]


@pytest.fixture(scope="module")
def pairs(synth_dir: Path) -> list[Pair]:
    visuals = sorted(synth_dir.glob("*/video_frame/*.jpg"))[:4]
    tactile = sorted(synth_dir.glob("*/gelsight_frame/*.jpg"))[:4]
    return [(v.read_bytes(), t.read_bytes()) for v, t in zip(visuals, tactile, strict=True)]


@pytest.fixture
def replica(start_server: Callable[..., ServerProcess]) -> Callable[[str], ServerProcess]:
    def start(url: str) -> ServerProcess:
        return start_server(
            VITAPES_GALLERY_URL=url,
            VITAPES_API_KEY=KEY,
            VITAPES_GALLERY_RESYNC_S="0.5",
            VITAPES_WARMUP="false",
            VITAPES_MAX_QUEUE_PAIRS="64",
        )

    return start


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def item(ref_id: str, pair: Pair, label: str = "Rubber") -> dict[str, str]:
    return {"id": ref_id, "label": label, "visual": b64(pair[0]), "tactile": b64(pair[1])}


def register(server: ServerProcess, *items: dict[str, str]) -> httpx.Response:
    return httpx.post(f"{server.url}/references", json={"items": list(items)}, headers=AUTH, timeout=60)


def runtime_ids(server: ServerProcess) -> list[str]:
    listing = httpx.get(f"{server.url}/references", timeout=10).json()["items"]
    return [i["id"] for i in listing if i["source"] == "runtime"]


def gallery_status(server: ServerProcess) -> str:
    r = httpx.get(f"{server.url}/health/ready", timeout=10)
    assert r.status_code == 200, r.text  # predictions work, so the replica stays ready either way
    return str(r.json()["detail"]["gallery"]["status"])


def best_match(server: ServerProcess, pair: Pair) -> str:
    body = {"pairs": [{"visual": b64(pair[0]), "tactile": b64(pair[1])}], "matches": 1}
    r = httpx.post(f"{server.url}/predict", json=body, timeout=60)
    assert r.status_code == 200, r.text
    return str(r.json()["results"][0]["matches"][0]["id"])


def expect_error(r: httpx.Response, status: int, code: str) -> None:
    assert r.status_code == status, r.text
    assert r.json()["error"]["code"] == code, r.text


def stored_ids(url: str) -> dict[str, int]:
    with psycopg.connect(url) as conn:
        return dict(conn.execute("SELECT id, count(*) FROM vitapes_references GROUP BY id").fetchall())


def test_database_down_at_start_then_back(
    replica: Callable[[str], ServerProcess], own_pg: PostgresServer, pairs: list[Pair]
) -> None:
    server = replica(own_pg.url)  # nothing listens on that port yet
    assert gallery_status(server) == "degraded"
    stats = httpx.get(f"{server.url}/stats", timeout=10).json()
    assert stats["ready"] is True
    assert stats["gallery"]["status"] == "degraded"
    bundled = {i["id"] for i in httpx.get(f"{server.url}/references", timeout=10).json()["items"]}
    assert best_match(server, pairs[0]) in bundled  # /predict goes on with the bundled references
    expect_error(register(server, item("lab/a", pairs[0])), 503, "gallery_unavailable")
    expect_error(httpx.delete(f"{server.url}/references/lab/a", headers=AUTH, timeout=10), 503, "gallery_unavailable")
    own_pg.start()
    assert wait_for(lambda: gallery_status(server) == "ok", 15.0), server.log()
    assert register(server, item("lab/a", pairs[0])).status_code == 201
    assert best_match(server, pairs[0]) == "lab/a"


def test_database_away_mid_run_loses_nothing_answered(
    replica: Callable[[str], ServerProcess], own_pg: PostgresServer, pairs: list[Pair]
) -> None:
    own_pg.start()
    server = replica(own_pg.url)
    assert register(server, item("lab/a", pairs[0])).status_code == 201
    own_pg.stop("immediate")  # a crash: connections cut, no checkpoint
    assert wait_for(lambda: gallery_status(server) == "degraded", 15.0), server.log()
    assert best_match(server, pairs[0]) == "lab/a"  # what was known stays searchable
    expect_error(register(server, item("lab/b", pairs[1])), 503, "gallery_unavailable")
    own_pg.start()
    assert wait_for(lambda: gallery_status(server) == "ok", 15.0), server.log()
    assert register(server, item("lab/b", pairs[1])).status_code == 201
    assert runtime_ids(server) == ["lab/a", "lab/b"]
    assert stored_ids(own_pg.url) == {"lab/a": 1, "lab/b": 1}


def _backend_blocked_in_write(conn: psycopg.Connection[Any]) -> int | None:
    """The pid of a service backend waiting for the lock we hold, having inserted its rows already."""
    row = conn.execute(
        "SELECT a.pid FROM pg_stat_activity a WHERE a.wait_event_type = 'Lock' "
        "AND a.query LIKE 'DELETE FROM vitapes_deletions%%' AND EXISTS (SELECT 1 FROM pg_locks l WHERE "
        "l.pid = a.pid AND l.relation = 'vitapes_references'::regclass AND l.mode = 'RowExclusiveLock')"
    ).fetchone()
    return None if row is None else int(row[0])


def test_kill_9_of_a_replica_inside_a_write_keeps_all_or_nothing(
    replica: Callable[[str], ServerProcess], pg_url: str, pairs: list[Pair]
) -> None:
    server = replica(pg_url)
    assert register(server, *(item(f"whole/{n}", p) for n, p in enumerate(pairs[:3]))).status_code == 201
    batch = [item(f"torn/{n}", p) for n, p in enumerate(pairs)]
    with psycopg.connect(pg_url, autocommit=True) as watch, psycopg.connect(pg_url) as holder:
        # Hold a lock the write needs after its INSERT, so the kill lands inside the transaction.
        holder.execute("LOCK TABLE vitapes_deletions IN ACCESS EXCLUSIVE MODE")
        threading.Thread(
            target=lambda: httpx.post(f"{server.url}/references", json={"items": batch}, headers=AUTH, timeout=60),
            daemon=True,
        ).start()
        assert wait_for(lambda: _backend_blocked_in_write(watch) is not None, 60.0), server.log()
        backend = _backend_blocked_in_write(watch)  # blocked until the rollback below
        server.proc.kill()
        server.proc.wait(10)
        holder.rollback()
        assert wait_for(
            lambda: (
                watch.execute("SELECT count(*) FROM pg_stat_activity WHERE wait_event_type = 'Lock'").fetchone() == (0,)
            ),
            30.0,
        )
        # The orphaned backend reads EOF from the dead client, aborts its transaction and exits.
        wait_until(
            lambda: (
                watch.execute("SELECT count(*) FROM pg_stat_activity WHERE pid = %s", (backend,)).fetchone() == (0,)
            ),
            timeout=30,
            what=f"the orphaned backend {backend} to exit",
        )
    stored = stored_ids(pg_url)
    assert {i for i in stored if i.startswith("whole/")} == {"whole/0", "whole/1", "whole/2"}
    assert not [i for i in stored if i.startswith("torn/")]


@pytest.mark.slow
def test_two_replicas_share_one_gallery(
    replica: Callable[[str], ServerProcess], pg_url: str, pairs: list[Pair]
) -> None:
    a, b = replica(pg_url), replica(pg_url)
    assert register(a, item("shared/1", pairs[0])).status_code == 201
    assert wait_for(lambda: "shared/1" in runtime_ids(b), 2.0), runtime_ids(b)  # the bound: within 2 s
    assert best_match(b, pairs[0]) == "shared/1"
    assert httpx.delete(f"{b.url}/references/shared/1", headers=AUTH, timeout=10).status_code == 204
    assert wait_for(lambda: "shared/1" not in runtime_ids(a), 2.0), runtime_ids(a)

    # 200 registrations over both replicas; 10 ids are sent to each of them at the same time.
    jobs = [(f"c/{n}", (a, b)[n % 2]) for n in range(180)]
    jobs += [(f"d/{n}", server) for n in range(10) for server in (a, b)]
    with ThreadPoolExecutor(16) as pool:
        codes = list(
            pool.map(lambda job: (job[0], register(job[1], item(job[0], pairs[len(job[0]) % 4])).status_code), jobs)
        )
    assert {code for _, code in codes} <= {201, 409}, codes
    created = [ref_id for ref_id, code in codes if code == 201]
    assert len(created) == len(set(created)) == 190  # every c/ once, and one of the two of each d/
    stored = stored_ids(pg_url)
    assert stored == dict.fromkeys(created, 1)
    assert wait_for(lambda: sorted(runtime_ids(a)) == sorted(created) and runtime_ids(a) == runtime_ids(b), 2.0), (
        len(runtime_ids(a)),
        len(runtime_ids(b)),
    )
