"""The reference gallery: search, mutations, persistence, and crash safety of its writes."""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from service.errors import UnknownReference
from service.gallery import FileStore, Gallery, ReferenceConflict
from service.gallery.search import Snapshot, apply_change, empty_references
from tests.helpers import wait_until
from vitapes_bundle.bundle import References


def file_gallery(bundled: References, data_dir: Path) -> Gallery:
    return Gallery(bundled, FileStore(data_dir, "m", bundled.embeddings.shape[1]))


def unit(v: list[float]) -> np.ndarray:
    a = np.asarray(v, np.float32)
    return a / np.linalg.norm(a)


@pytest.fixture
def bundled() -> References:
    return References(np.stack([unit([1, 0, 0]), unit([0, 1, 0])]), np.array(["a", "b"]), np.array(["A", "B"]))


def test_search_ranks_by_cosine(bundled: References, tmp_path: Path) -> None:
    g = file_gallery(bundled, tmp_path)
    found = g.search(np.stack([unit([0.9, 0.1, 0]), unit([0, 0, 1])]), 2)
    assert [m.id for m in found[0]] == ["a", "b"]
    assert found[0][0].similarity > found[0][1].similarity
    assert g.search(np.stack([unit([1, 0, 0])]), 0) == [[]]


def test_runtime_references_persist_across_restarts(bundled: References, tmp_path: Path) -> None:
    g = file_gallery(bundled, tmp_path)
    g.add(["c"], ["C"], np.stack([unit([0, 0, 1])]))
    assert [i["source"] for i in g.items()] == ["bundled", "bundled", "runtime"]
    again = file_gallery(bundled, tmp_path)
    assert [m.id for m in again.search(np.stack([unit([0, 0, 1])]), 1)[0]] == ["c"]
    again.delete("c")
    assert len(file_gallery(bundled, tmp_path)) == 2


def test_mutation_errors(bundled: References, tmp_path: Path) -> None:
    g = file_gallery(bundled, tmp_path)
    with pytest.raises(ReferenceConflict, match="bundled"):
        g.add(["a"], ["A"], np.stack([unit([1, 1, 0])]))
    with pytest.raises(ReferenceConflict, match="bundle"):
        g.delete("a")
    with pytest.raises(UnknownReference, match="zzz"):
        g.delete("zzz")
    g.add(["c"], ["C"], np.stack([unit([0, 0, 1])]))
    with pytest.raises(ReferenceConflict, match="already registered"):  # a batch is all or nothing
        g.add(["d", "c"], ["D", "C2"], np.stack([unit([0, 1, 1]), unit([1, 0, 1])]))
    assert [i["id"] for i in g.items()] == ["a", "b", "c"]
    assert [i["id"] for i in file_gallery(bundled, tmp_path).items()] == ["a", "b", "c"]


def test_search_top_k_matches_a_full_sort() -> None:
    rng = np.random.default_rng(3)
    refs = rng.standard_normal((500, 16)).astype(np.float32)
    refs /= np.linalg.norm(refs, axis=1, keepdims=True)
    snap = Snapshot.of(
        References(refs, np.array([f"r{i}" for i in range(500)]), np.array(["L"] * 500)), empty_references(16)
    )
    queries = refs[:4] + 0.1 * rng.standard_normal((4, 16)).astype(np.float32)
    for k in (1, 7, 500, 900):
        found = snap.search(queries, k)
        expected = np.argsort(-(queries @ refs.T), axis=1)[:, : min(k, 500)]
        assert [[m.id for m in row] for row in found] == [[f"r{j}" for j in row] for row in expected]


def test_apply_change_deletes_then_appends() -> None:
    def refs(*ids: str) -> References:
        return References(np.eye(len(ids), 4, dtype=np.float32), np.array(ids, str), np.array(ids, str))

    out = apply_change(refs("a", "b", "c"), ["b"], refs("c", "d"))
    assert out.ids.tolist() == ["a", "c", "d"]
    assert out.embeddings.shape == (3, 4)
    assert apply_change(refs("a"), ["zz"], empty_references(4)).ids.tolist() == ["a"]


WRITER = textwrap.dedent("""
    import sys
    import numpy as np
    from pathlib import Path
    from vitapes_bundle.bundle import References
    from service.gallery import FileStore, Gallery
    refs = References(np.eye(1, 64, dtype=np.float32), np.array(["seed"]), np.array(["S"]))
    g = Gallery(refs, FileStore(Path(sys.argv[1]), "m", 64))
    big = np.random.default_rng(0).standard_normal((20000, 64)).astype(np.float32)
    big /= np.linalg.norm(big, axis=1, keepdims=True)
    i = 0
    print("ready", flush=True)
    while True:  # rewrite the store over and over until killed
        g.add([f"r{i}"], ["L"], big[i % 20000:i % 20000 + 1]); i += 1
        if i == 1:
            g.add([f"pad{j}" for j in range(20000)], ["P"] * 20000, big)
""")


def test_kill_9_during_writes_leaves_a_loadable_gallery(tmp_path: Path) -> None:
    root = Path(__file__).resolve().parents[2]
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(tmp_path)], cwd=root, stdout=subprocess.PIPE)
    assert proc.stdout is not None
    assert proc.stdout.readline().strip() == b"ready"
    store = tmp_path / "m" / "references.npz"

    def rewriting_large() -> bool:
        # The padded store (20 001 rows of 256 bytes) is written, and a rewrite's temporary file is open.
        with contextlib.suppress(FileNotFoundError):  # before the first write, or renamed meanwhile
            return store.stat().st_size > 20_000 * 64 * 4 and any(store.parent.glob(".references.npz.*.tmp"))
        return False

    try:
        wait_until(rewriting_large, timeout=60, what="the writer inside a large rewrite", interval=0.005)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    refs = References(np.eye(1, 64, dtype=np.float32), np.array(["seed"]), np.array(["S"]))
    g = Gallery(refs, FileStore(tmp_path, "m", 64))  # loads whatever the last complete write left
    assert len(g) >= 2  # a torn write would have left an unreadable store and only the seed


def test_gallery_url_must_be_postgresql(tmp_path: Path) -> None:
    from pydantic import ValidationError

    from service.settings import Settings

    with pytest.raises(ValidationError, match="postgresql://"):
        Settings(gallery_url="mysql://db/x")
    assert Settings(gallery_url="postgresql://u:p@db:5432/x").gallery_url is not None
    assert "p@db" not in repr(Settings(gallery_url="postgresql://u:p@db:5432/x"))  # a secret: never logged


def test_a_full_disk_keeps_the_previous_file_and_the_served_gallery(
    bundled: References, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import errno

    from service.errors import StorageFull
    from service.gallery import file_store

    g = file_gallery(bundled, tmp_path)
    g.add(["r1"], ["R"], unit([0, 0, 1])[None])
    store = tmp_path / "m" / "references.npz"
    before = store.read_bytes()

    def full(*_: object, **__: object) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(file_store.np, "savez", full)
    with pytest.raises(StorageFull, match="is full; nothing was changed"):
        g.add(["r2"], ["R"], unit([1, 1, 0])[None])
    with pytest.raises(StorageFull):
        g.delete("r1")
    assert store.read_bytes() == before
    assert [p.name for p in store.parent.iterdir()] == ["references.npz"]  # no temporary file left
    assert [i["id"] for i in g.items()] == ["a", "b", "r1"]
    assert g.search(unit([0, 0, 1])[None], 1)[0][0].id == "r1"


def test_each_version_keeps_its_own_references_and_lists_the_others(bundled: References, tmp_path: Path) -> None:
    def gallery(version: str) -> Gallery:
        store = FileStore(tmp_path, "m", 3, version)
        return Gallery(bundled, store)

    old = gallery("1.0.0")
    old.add(["c", "d"], ["C", "D"], np.stack([unit([0, 0, 1]), unit([0, 1, 1])]))
    new = gallery("1.1.0")
    # the old version's embeddings are never searched by the new one, but they are listed
    assert [i["id"] for i in new.items()] == ["a", "b"]
    assert new.status()["stale_references"] == {"1.0.0": 2}
    with pytest.raises(UnknownReference, match="registered under version '1.0.0'.*register it again"):
        new.delete("c")
    new.add(["c"], ["C"], np.stack([unit([0, 0, 1])]))  # registered again under the new version
    assert [m.id for m in new.search(np.stack([unit([0, 0, 1])]), 1)[0]] == ["c"]
    assert [i["id"] for i in gallery("1.0.0").items()] == ["a", "b", "c", "d"]  # the old ones stay as they were


def test_a_gallery_from_before_versions_is_taken_as_the_served_versions(bundled: References, tmp_path: Path) -> None:
    file_gallery(bundled, tmp_path).add(["c"], ["C"], np.stack([unit([0, 0, 1])]))  # <data>/m/references.npz
    adopted = Gallery(bundled, FileStore(tmp_path, "m", 3, "1.0.0"))
    assert [i["id"] for i in adopted.items()] == ["a", "b", "c"]
    adopted.delete("c")  # the next change writes the version's own file
    assert (tmp_path / "m" / "1.0.0" / "references.npz").exists()
