"""OUT.parquet of predict-recording: one row a pair, `stamp_ns` (int64, the tactile frame's header
stamp), `camera_stamp_ns` (int64), `<head>` (string, the top label) and `<head>_score` (float32, its
probability) for every head of the model, `embedding` (list of float32). Rows are in the tactile
frames' order, their stamps increasing. Shards and their checks are embed-dataset's
(service.client.embed_store); the merge streams, a row group at a time, so it holds no more than a
shard in memory however long the recording."""

from __future__ import annotations

import os
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import pyarrow as pa

from service.client.embed_store import PART_ROWS, ShardedParquet
from service.client.recordings import RecordingError
from service.client.recordings.answers import Answer
from service.client.recordings.source import Frame

__all__ = ["RESERVED", "RecordingParquet", "head_columns"]

RESERVED = ("stamp_ns", "camera_stamp_ns", "embedding")


def head_columns(heads: Sequence[str]) -> list[str]:
    """`<head>`, `<head>_score` of each head; RecordingError if one would take another column's name."""
    columns = [name for head in heads for name in (head, f"{head}_score")]
    clash = sorted(set(columns) & set(RESERVED)) or sorted({c for c in columns if columns.count(c) > 1})
    if clash:
        raise RecordingError(f"the model's heads ({', '.join(heads)}) would make a second column {clash[0]!r}")
    return columns


class RecordingParquet(ShardedParquet):
    error = RecordingError
    command = "predict-recording"

    def __init__(self, out: Path, heads: Sequence[str], metadata: Mapping[str, str]) -> None:
        head_columns(heads)
        fields: list[tuple[str, Any]] = [("stamp_ns", pa.int64()), ("camera_stamp_ns", pa.int64())]
        fields += [f for head in heads for f in ((head, pa.string()), (f"{head}_score", pa.float32()))]
        fields.append(("embedding", pa.list_(pa.float32())))
        super().__init__(out, fields, metadata)
        self.heads = list(heads)

    def last_stamp(self) -> int | None:
        stamps: list[int] = []
        for path in self.files():
            self.check(path)
            column = self.pq.read_table(path, columns=["stamp_ns"]).column("stamp_ns").to_pylist()
            stamps.extend(column[-1:])  # the rows' stamps increase
        return max(stamps, default=None)

    def copied(self, _topic: str) -> int:
        return 0  # a Parquet file holds answers only

    def add_answer(self, answer: Answer) -> None:
        result = answer.result
        missing = [h for h in self.heads if not result.predictions.get(h)]
        if missing or result.embedding is None:
            raise RecordingError(f"the server answered the pair at {answer.stamp_ns} without {missing or 'embedding'}")
        tops = [(result.predictions[h][0].label, result.predictions[h][0].score) for h in self.heads]
        self.add([(answer.stamp_ns, answer.camera_stamp_ns, *(v for top in tops for v in top), result.embedding)])

    def add_input(self, _frame: Frame) -> None:
        raise RecordingError("a Parquet file holds answers only: --with-inputs is for an .mcap --out")

    def merge(self) -> int:
        """OUT.parquet rewritten from itself and the shards, streamed a row group at a time: a row
        whose stamp is not after the previous one's (a shard merged before a crash removed it) once."""
        self.flush()
        files = self.files()
        if files == [self.out]:
            return int(self.pq.read_metadata(self.out).num_rows)
        tmp = self.out.with_name(f".{self.out.name}.tmp")
        last, rows = -(1 << 63), 0
        with self.pq.ParquetWriter(tmp, self.schema) as writer:
            for path in files:
                with self.pq.ParquetFile(path) as part:
                    for batch in part.iter_batches(batch_size=PART_ROWS):
                        keep = []
                        for i, stamp in enumerate(batch.column(0).to_pylist()):
                            if stamp > last:
                                keep.append(i)
                                last = stamp
                        if keep:
                            table = self.pa.Table.from_batches([batch.take(self.pa.array(keep, self.pa.int64()))])
                            writer.write_table(table.replace_schema_metadata(None).cast(self.schema))
                            rows += len(keep)
        os.replace(tmp, self.out)
        shutil.rmtree(self.parts, ignore_errors=True)
        return rows
