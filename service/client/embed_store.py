"""The Parquet file embed-dataset writes, and its shards: FILE.parquet and
FILE.parquet.parts/part-NNNNNN.parquet (service.client.embed_dataset says why shards);
`ShardedParquet` is the part predict-recording shares (service.client.recordings.parquet_out).
pyarrow is imported when a store is made, not with this module: importing service.client stays light."""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = [
    "PART_ROWS",
    "EmbedDatasetError",
    "MissingDependency",
    "PartStore",
    "Row",
    "ShardedParquet",
    "pyarrow_modules",
    "settings_differ",
]

PART_ROWS = 256  # rows a shard holds: what a process killed outright can lose
Row = tuple[str, list[float], str, float]  # id, embedding, category, category_score


class EmbedDatasetError(RuntimeError):
    """The run cannot go on as asked: another model's rows in FILE, a head the model lacks (exit 2)."""


class MissingDependency(EmbedDatasetError):
    """pyarrow, which writes the Parquet file, is not installed."""


def pyarrow_modules() -> tuple[Any, Any]:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise MissingDependency(
            "embed-dataset writes Parquet with pyarrow, which is missing: pip install pyarrow"
        ) from None
    return pa, pq


def settings_differ(path: Path, found: Mapping[str, str], wanted: Mapping[str, str], start_over: str) -> str | None:
    """Why the `vitapes.*` metadata `found` in `path` is not `wanted` (the model and version first:
    embeddings of two models do not compare), or None."""
    model, version = wanted["vitapes.model"], wanted["vitapes.version"]
    if (found.get("vitapes.model", "?"), found.get("vitapes.version", "?")) != (model, version):
        return (
            f"{path} holds embeddings of {found.get('vitapes.model', '?')} {found.get('vitapes.version', '?')}, "
            f"the server serves {model} {version}: embeddings of two models do not compare; {start_over}"
        )
    for key, want in wanted.items():
        if found.get(key) != want:
            return (
                f"{path} was written with {key.removeprefix('vitapes.')} {found.get(key)!r}, this run has "
                f"{want!r}: rows of both do not belong in one file; {start_over}"
            )
    return None


class ShardedParquet:
    """OUT.parquet and its shards OUT.parquet.parts/part-NNNNNN.parquet (this module's docstring), of
    rows that are tuples in the order of `fields` (name, pyarrow type); `metadata` (the model and
    version first) is written into every file and must match in a file resumed. Its subclasses say
    how the file is merged; `error` is what they raise and `command` whom the messages name."""

    error: type[Exception] = EmbedDatasetError
    command = "embed-dataset"

    def __init__(self, out: Path, fields: Sequence[tuple[str, Any]], metadata: Mapping[str, str]) -> None:
        self.pa, self.pq = pyarrow_modules()
        self.out, self.parts = out, out.with_name(out.name + ".parts")
        self.metadata = dict(metadata)
        self.schema = self.pa.schema(list(fields), metadata=self.metadata)
        self._rows: list[tuple[Any, ...]] = []

    def files(self) -> list[Path]:
        return ([self.out] if self.out.is_file() else []) + sorted(self.parts.glob("part-*.parquet"))

    def check(self, path: Path) -> None:
        """`path` is a Parquet file of this command with the same model and settings, else `error`."""
        try:
            meta = self.pq.read_schema(path).metadata or {}
        except (OSError, self.pa.ArrowException) as exc:
            raise self.error(f"{path}: not a Parquet file {self.command} can resume ({exc})") from None
        found = {k.decode(): v.decode() for k, v in meta.items() if k.startswith(b"vitapes.")}
        start_over = f"write to another --out, or delete {self.out} and {self.parts} to start over"
        if (why := settings_differ(path, found, self.metadata, start_over)) is not None:
            raise self.error(why)

    def add(self, rows: Iterable[tuple[Any, ...]]) -> None:
        self._rows.extend(rows)
        if len(self._rows) >= PART_ROWS:
            self.flush()

    def flush(self) -> None:
        """The buffered rows as the next shard, written whole or not at all."""
        if not self._rows:
            return
        columns = [list(c) for c in zip(*self._rows, strict=True)]
        arrays = [self.pa.array(c, type=f.type) for c, f in zip(columns, self.schema, strict=True)]
        table = self.pa.Table.from_arrays(arrays, schema=self.schema)
        self.parts.mkdir(parents=True, exist_ok=True)
        existing = [int(p.stem.split("-")[1]) for p in self.parts.glob("part-*.parquet")]
        path = self.parts / f"part-{max(existing, default=-1) + 1:06d}.parquet"
        self.write(table, path)
        self._rows.clear()

    def write(self, table: Any, path: Path) -> None:
        """`table` into `path`, whole or not at all."""
        tmp = path.with_name(f".{path.name}.tmp")  # not a part-*.parquet: never read half-written
        self.pq.write_table(table, tmp)
        os.replace(tmp, path)


class PartStore(ShardedParquet):
    """embed-dataset's rows (`Row`): merged in the data set's order, one row an id."""

    def __init__(self, out: Path, model: tuple[str, str]) -> None:
        pa, _ = pyarrow_modules()
        fields = [
            ("id", pa.string()),
            ("embedding", pa.list_(pa.float32())),
            ("category", pa.string()),
            ("category_score", pa.float32()),
        ]
        super().__init__(out, fields, {"vitapes.model": model[0], "vitapes.version": model[1]})
        self.model = model

    def ids(self) -> set[str]:
        """The ids already written, after checking each file holds this model's rows."""
        found: set[str] = set()
        for path in self.files():
            self.check(path)
            found.update(self.pq.read_table(path, columns=["id"]).column("id").to_pylist())
        return found

    def merge(self, order: Sequence[str]) -> int:
        """FILE.parquet rewritten from itself and the shards: one row an id, in `order` (ids it
        does not name last); the shards removed. Returns the rows it holds."""
        self.flush()
        files = self.files()
        if files == [self.out]:
            return int(self.pq.read_metadata(self.out).num_rows)
        tables = [self.pq.read_table(p).replace_schema_metadata(None) for p in files]
        table = self.pa.concat_tables(tables) if tables else self.schema.empty_table()
        ids = table.column("id").to_pylist()
        first: dict[str, int] = {}
        for i, row_id in enumerate(ids):
            first.setdefault(row_id, i)  # a shard merged before a crash removed it: once
        position = {row_id: i for i, row_id in enumerate(order)}
        keep = sorted(first.values(), key=lambda i: position.get(ids[i], len(position)))
        self.write(table.take(keep).cast(self.schema), self.out)
        shutil.rmtree(self.parts, ignore_errors=True)
        return len(keep)
