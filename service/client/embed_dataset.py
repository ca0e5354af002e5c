"""Every pair of a data set embedded through the service, one Parquet row a pair, resumable:
`python -m service.client embed-dataset DATA --url URL --out FILE.parquet [--limit N] [--register]`.

DATA is a folder in the Touch-and-Go layout, what `python -m model_export synth` writes: split files
`train.txt` / `val.txt` / `test.txt` of `folder/frame.jpg,label` lines, `category_reference.txt`
(`Name: id`), and each pair's images at `folder/video_frame/frame.jpg` and
`folder/gelsight_frame/frame.jpg`. A row's id is its split file's entry without the extension
(`20220604_000000/0030000000`). The files go on the wire as they are (base64 in the JSON body):
the server decodes them, so this module needs no image library.

Each request is one POST /predict of up to the server's max batch size of pairs with
`include_embedding` and `top_k=1`: the embedding and the category come from one engine call. The
rows are `id` (string), `embedding` (list of float32, L2-normalised), `category` (the top-1 label)
and `category_score` (its softmax probability); the file's metadata names the model and version.

Resuming: a Parquet file cannot be appended to, so rows go into shards first,
`FILE.parquet.parts/part-NNNNNN.parquet`, each written whole (a temporary file, then a rename) every
PART_ROWS rows and when the run ends, fails or is interrupted. At the end FILE.parquet is rewritten
from its own rows and the shards, one row an id, in the split files' order, and the shards are
removed. A later run reads the ids in FILE.parquet and in the shards and embeds only the others;
a process killed outright loses at most its unwritten shard's rows. Rows of another model are
refused (embeddings of two models do not compare).
"""

from __future__ import annotations

import asyncio
import os
import time
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from service.client.bulk import Plan, Progress, plan_for, plan_requests, retrying, unknown_sensor
from service.client.dataset import Dataset, DatasetPair, LayoutError, read_dataset
from service.client.embed_store import EmbedDatasetError, MissingDependency, PartStore, Row, pyarrow_modules
from service.client.values import Pair, Reference

if TYPE_CHECKING:
    from service.client.async_client import AsyncVitapesClient
    from service.protocol.answers import PairResult

__all__ = [
    "Dataset",
    "DatasetPair",
    "EmbedDatasetError",
    "EmbedSummary",
    "LayoutError",
    "MissingDependency",
    "Plan",
    "PartStore",
    "embed_dataset",
    "plan_requests",
    "read_dataset",
]


# -- the run ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EmbedSummary:
    out: Path
    rows: int  # rows FILE.parquet holds now
    embedded: int  # pairs embedded in this run
    remaining: int  # pairs of the data set not in FILE.parquet yet (a run with --limit)
    registered: int  # references registered in this run
    seconds: float  # the embedding's wall time in this run
    plan: Plan

    @property
    def pairs_per_s(self) -> float:
        return self.embedded / self.seconds if self.seconds > 0 else 0.0

    def line(self) -> str:
        return (
            f"embedded {self.embedded} pairs in {self.seconds:.1f} s ({self.pairs_per_s:.2f} pairs/s, "
            f"{self.plan.concurrency} requests of {self.plan.pairs_per_request} pairs in flight); {self.out} "
            f"holds {self.rows} rows, {self.remaining} pairs to go; {self.registered} references registered"
        )


async def embed_dataset(
    client: AsyncVitapesClient,
    data: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    limit: int | None = None,
    register: bool = False,
    concurrency: int | None = None,
    pairs_per_request: int | None = None,
    sensor: str | None = None,
    progress: bool = False,
) -> EmbedSummary:
    """Embed the pairs of `data` not yet in `out` (at most `limit` of them) into `out`; `register`:
    then put every row not yet in the gallery there, under its id and its category's name."""
    pyarrow_modules()  # before any work: it writes the file
    dataset = read_dataset(Path(data))
    info = await client.model()
    heads = [h["name"] for h in info.get("outputs", {}).get("heads", [])]
    if "category" not in heads:
        raise EmbedDatasetError(f"{info['name']} has no category head (its heads: {', '.join(heads)})")
    model = (str(info["name"]), str(info["version"]))
    plan = await plan_for(client, model[0], concurrency, pairs_per_request)
    sensor = _sensor_for(info, dataset, sensor)
    store = PartStore(Path(out), model)
    done = store.ids()
    todo = [p for p in dataset.pairs if p.id not in done][:limit]
    start = time.perf_counter()
    try:
        await _embed(client, todo, plan, sensor, store, model, progress)
    finally:
        store.flush()  # also when cut short: the next run goes on from here
    seconds = time.perf_counter() - start
    rows = store.merge([p.id for p in dataset.pairs])
    written = store.ids()
    registered = await _register(client, dataset, written, plan, sensor, progress) if register else 0
    remaining = sum(p.id not in written for p in dataset.pairs)
    return EmbedSummary(Path(out), rows, len(todo), remaining, registered, seconds, plan)


def _sensor_for(info: Mapping[str, Any], dataset: Dataset, sensor: str | None) -> str | None:
    """The sensor each pair names: only to a model fed difference frames (another refuses the
    field), the one asked for, else the data set's own (its synth.json), else the model's default."""
    if not info.get("preprocess", {}).get("tactile_reference"):
        return None
    name = sensor or dataset.sensor
    if (why := unknown_sensor(info, name)) is not None:
        raise EmbedDatasetError(why)
    return name


async def _embed(
    client: AsyncVitapesClient,
    todo: list[DatasetPair],
    plan: Plan,
    sensor: str | None,
    store: PartStore,
    model: tuple[str, str],
    progress: bool,
) -> None:
    bar = Progress(len(todo), "embed", progress)

    async def one(chunk: list[DatasetPair]) -> None:
        pairs = [Pair(p.visual, p.tactile, sensor=sensor) for p in chunk]
        answer = await retrying(
            lambda: client.predict_pairs(pairs, top_k=1, matches=0, include_embedding=True, timeout_ms=None)
        )
        if (answer.model.name, answer.model.version) != model:
            raise EmbedDatasetError(
                f"the server's model changed during the run, from {model[0]} {model[1]} to {answer.model.name} "
                f"{answer.model.version}; the rows so far are kept: write the rest to another --out"
            )
        store.add(_row(p, r) for p, r in zip(chunk, answer.results, strict=True))
        bar.advance(len(chunk))

    try:
        await _in_flight(_chunks(todo, plan.pairs_per_request), plan.concurrency, one)
    finally:
        bar.close()


def _row(pair: DatasetPair, result: PairResult) -> Row:
    if result.embedding is None:  # asked for with include_embedding: a server that ignores it is wrong
        raise EmbedDatasetError(f"the server answered {pair.id} without its embedding")
    best = result.predictions["category"][0]
    return pair.id, result.embedding, best.label, best.score


async def _register(
    client: AsyncVitapesClient,
    dataset: Dataset,
    written: set[str],
    plan: Plan,
    sensor: str | None,
    progress: bool,
) -> int:
    """POST /references of the rows written and not yet in the gallery (a rerun adds none twice)."""
    listed = {item.id for item in (await client.references()).items}
    todo = [p for p in dataset.pairs if p.id in written and p.id not in listed]
    bar = Progress(len(todo), "register", progress)

    async def one(chunk: list[DatasetPair]) -> None:
        items = [Reference(p.id, p.label, p.visual, p.tactile, sensor=sensor) for p in chunk]
        await retrying(lambda: client.add_references(items))
        bar.advance(len(chunk))

    try:
        await _in_flight(_chunks(todo, plan.pairs_per_request), plan.concurrency, one)
    finally:
        bar.close()
    return len(todo)


def _chunks(pairs: list[DatasetPair], size: int) -> list[list[DatasetPair]]:
    return [pairs[i : i + size] for i in range(0, len(pairs), size)]


async def _in_flight(
    chunks: list[list[DatasetPair]], concurrency: int, work: Callable[[list[DatasetPair]], Awaitable[None]]
) -> None:
    """`work` over `chunks`, `concurrency` at a time; the first failure cancels the rest and is raised."""
    pending = iter(chunks)

    async def worker() -> None:
        for chunk in pending:  # one iterator for all: each worker takes the next chunk
            await work(chunk)

    tasks = [asyncio.create_task(worker()) for _ in range(min(concurrency, len(chunks)))]
    try:
        await asyncio.gather(*tasks)
    finally:
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
