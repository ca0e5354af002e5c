"""Gallery scale: search time per query and memory per replica for N references (in-memory matrix).

For each N: random L2-normalised float32 references of the model's width; the time of
`Snapshot.search` (what /predict runs: one matrix product per batch, top-k by argpartition) at
batch 1 and at batch 8 (median of repeats, per query), the matrix's size, the process's resident
memory once it is built, and the time and peak memory of one change (one reference added: the
copy-on-write rebuild every replica does on every change).

    python -m bench.gallery --sizes 10000,100000,1000000 --dim 384 --out out/gallery
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from service.bundle import References
from service.gallery.search import Snapshot, apply_change, empty_references


def rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def unit_rows(rng: np.random.Generator, n: int, dim: int) -> np.ndarray:
    out = np.empty((n, dim), np.float32)
    for start in range(0, n, 65536):  # in chunks: no float64 copy of the whole matrix
        block = rng.standard_normal((min(65536, n - start), dim), dtype=np.float32)
        out[start:start + len(block)] = block / np.linalg.norm(block, axis=1, keepdims=True)
    return out


def per_query_ms(snap: Snapshot, queries: np.ndarray, k: int, repeats: int) -> float:
    snap.search(queries, k)  # warm
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        snap.search(queries, k)
        times.append((time.perf_counter() - t) * 1000 / len(queries))
    return statistics.median(times)


def measure(n: int, dim: int, k: int, repeats: int, rng: np.random.Generator) -> dict[str, Any]:
    before = rss_mib()
    runtime = References(unit_rows(rng, n, dim), np.array([f"r{i}" for i in range(n)], object),
                         np.array(["L"] * n, object))
    bundled = empty_references(dim)
    snap = Snapshot.of(bundled, runtime)
    built = rss_mib()
    queries = unit_rows(rng, 8, dim)
    row: dict[str, Any] = {"references": n, "dim": dim, "matrix_mib": round(runtime.embeddings.nbytes / 2**20, 1),
                           "rss_growth_mib": round(built - before, 1)}
    row["search_ms_per_query_batch1"] = round(per_query_ms(snap, queries[:1], k, repeats), 3)
    row["search_ms_per_query_batch8"] = round(per_query_ms(snap, queries, k, repeats), 3)
    t = time.perf_counter()
    added = References(unit_rows(rng, 1, dim), np.array(["new"]), np.array(["L"]))
    runtime = apply_change(runtime, (), added)
    snap = Snapshot.of(bundled, runtime)
    row["change_ms"] = round((time.perf_counter() - t) * 1000, 1)
    row["peak_rss_mib"] = round(peak_mib(), 1)
    del runtime, snap
    return row


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.gallery", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", default="10000,100000,1000000", help="reference counts, comma-separated")
    p.add_argument("--dim", type=int, default=384)
    p.add_argument("--k", type=int, default=5, help="matches per query (/predict's default)")
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--out", type=Path, default=Path("out/gallery"))
    args = p.parse_args(argv)
    rng = np.random.default_rng(0)
    rows = [measure(int(n), args.dim, args.k, args.repeats, rng) for n in args.sizes.split(",")]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "gallery.json").write_text(json.dumps(rows, indent=2) + "\n")
    for row in rows:
        print(json.dumps(row))
    return 0


if __name__ == "__main__":
    sys.exit(main())
