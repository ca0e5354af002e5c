"""OUT.mcap of predict-recording: ROS 2 messages (profile ros2, CDR) that Foxglove shows without a
plugin. Each answer is logged at its tactile frame's header stamp (log and publish time) on two
topics: /vitapes/predictions, a std_msgs/String whose `data` is the JSON of the pair's /predict
result (`predictions`, `matches`) with `stamp_ns`, `camera_stamp_ns` and `model`; and
/vitapes/embedding, a std_msgs/Float32MultiArray (one dimension, `embedding`). With --with-inputs
the camera and tactile messages are copied in as ROS 2 sensor_msgs, logged at their header stamps
too (their recorded log time as publish time), so a frame and its answer share an instant.

Shards, as embed-dataset's: OUT.mcap.parts/part-<run>-NNNNNN.mcap, each a finished MCAP file
(written under a hidden name, then renamed) every PART_ROWS answers and when the run stops. Each file
carries two metadata records: `vitapes` (the model and settings, checked when resuming) and
`vitapes.progress` (answers, the last answer's stamp, the input messages copied per topic and,
in OUT, the shards merged into it: a merge cut short between replacing OUT and removing them is
finished on the next run). mcap-ros2-support encodes the messages; the merge copies records as
they are with mcap's own reader and writer, one message at a time."""

from __future__ import annotations

import json
import os
import secrets
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Schema
from mcap.writer import Writer as McapWriter
from mcap_ros2.writer import Writer as Ros2Writer

from service.client.embed_store import PART_ROWS, settings_differ
from service.client.recordings import RecordingError
from service.client.recordings.answers import Answer
from service.client.recordings.images import COMPRESSED, RAW
from service.client.recordings.source import Frame

__all__ = ["EMBEDDING", "MSGDEFS", "PREDICTIONS", "RecordingMcap"]

PREDICTIONS = "/vitapes/predictions"
EMBEDDING = "/vitapes/embedding"
STRING = "std_msgs/msg/String"
FLOAT32_ARRAY = "std_msgs/msg/Float32MultiArray"
SEP = "=" * 80
_HEADER = f"{SEP}\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
_TIME = f"{SEP}\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
# The ROS 2 message definitions (what `ros2 interface show` prints, dependencies after a ==== line).
MSGDEFS = {
    STRING: "string data\n",
    FLOAT32_ARRAY: (
        f"std_msgs/MultiArrayLayout layout\nfloat32[] data\n{SEP}\nMSG: std_msgs/MultiArrayLayout\n"
        f"std_msgs/MultiArrayDimension[] dim\nuint32 data_offset\n{SEP}\nMSG: std_msgs/MultiArrayDimension\n"
        "string label\nuint32 size\nuint32 stride\n"
    ),
    RAW: (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\n"
        f"uint32 step\nuint8[] data\n{_HEADER}{_TIME}"
    ),
    COMPRESSED: f"std_msgs/Header header\nstring format\nuint8[] data\n{_HEADER}{_TIME}",
}


class RecordingMcap:
    def __init__(self, out: Path, metadata: Mapping[str, str]) -> None:
        self.out, self.parts = out, out.with_name(out.name + ".parts")
        self.metadata = dict(metadata)
        self.run = secrets.token_hex(4)  # shard names of this run: never those a merged OUT lists
        self._shards = 0
        self._file: IO[bytes] | None = None
        self._writer: Any = None  # a mcap_ros2 Writer (its methods are not annotated)
        self._schemas: dict[str, Schema] = {}
        self._progress = _Progress()
        self._read: dict[Path, dict[str, dict[str, str]]] = {}  # the files' records, read once
        self._finish_cut_merge()

    # -- reading what is there ------------------------------------------------------------------
    def files(self) -> list[Path]:
        return ([self.out] if self.out.is_file() else []) + sorted(self.parts.glob("part-*.mcap"))

    def _records(self, path: Path) -> dict[str, dict[str, str]]:
        """The `vitapes` and `vitapes.progress` metadata of `path`, after checking the settings."""
        if path in self._read:
            return self._read[path]
        try:
            with path.open("rb") as f:
                records = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
        except (McapError, OSError, ValueError, EOFError) as exc:
            raise RecordingError(f"{path}: not an MCAP file predict-recording can resume ({exc!r})") from None
        if "vitapes" not in records or "vitapes.progress" not in records:
            raise RecordingError(f"{path}: an MCAP file predict-recording did not write; write to another --out")
        start_over = f"write to another --out, or delete {self.out} and {self.parts} to start over"
        if (why := settings_differ(path, records["vitapes"], self.metadata, start_over)) is not None:
            raise RecordingError(why)
        self._read[path] = records
        return records

    def _finish_cut_merge(self) -> None:
        if self.out.is_file():
            merged = self._records(self.out)["vitapes.progress"].get("merged", "")
            for name in filter(None, merged.split(",")):
                (self.parts / name).unlink(missing_ok=True)

    def last_stamp(self) -> int | None:
        stamps = [self._records(p)["vitapes.progress"].get("last_stamp_ns", "") for p in self.files()]
        return max((int(s) for s in stamps if s), default=None)

    def copied(self, topic: str) -> int:
        return sum(int(self._records(p)["vitapes.progress"].get(f"copied:{topic}", 0)) for p in self.files())

    # -- writing shards -------------------------------------------------------------------------
    def _shard(self) -> Any:
        if self._writer is None:
            self.parts.mkdir(parents=True, exist_ok=True)
            self._file = (self.parts / f".part-{self.run}-{self._shards:06d}.mcap.tmp").open("wb")
            self._writer = Ros2Writer(self._file)
            self._schemas = {}
        return self._writer

    def _write(self, topic: str, msgtype: str, message: Mapping[str, Any], log_ns: int, publish_ns: int) -> None:
        writer = self._shard()
        if msgtype not in self._schemas:
            self._schemas[msgtype] = writer.register_msgdef(msgtype, MSGDEFS[msgtype])
        writer.write_message(topic, self._schemas[msgtype], message, log_time=log_ns, publish_time=publish_ns)

    def add_answer(self, answer: Answer) -> None:
        if answer.result.embedding is None:
            raise RecordingError(f"the server answered the pair at {answer.stamp_ns} without its embedding")
        stamps = {"stamp_ns": answer.stamp_ns, "camera_stamp_ns": answer.camera_stamp_ns}
        body = {**stamps, "model": answer.model.model_dump(), **answer.result.model_dump(exclude={"embedding"})}
        self._write(PREDICTIONS, STRING, {"data": json.dumps(body)}, answer.stamp_ns, answer.stamp_ns)
        size = len(answer.result.embedding)
        layout = {"dim": [{"label": "embedding", "size": size, "stride": size}], "data_offset": 0}
        array = {"layout": layout, "data": answer.result.embedding}
        self._write(EMBEDDING, FLOAT32_ARRAY, array, answer.stamp_ns, answer.stamp_ns)
        self._progress.answer(answer.stamp_ns)
        if self._progress.answers >= PART_ROWS:
            self.flush()

    def add_input(self, frame: Frame) -> None:
        self._write(frame.topic, frame.msgtype, _ros2_image(frame), frame.stamp_ns, frame.log_ns)
        self._progress.copy(frame.topic)

    def flush(self) -> None:
        if self._writer is None or self._file is None:
            return
        self._writer.add_metadata("vitapes", self.metadata)
        self._writer.add_metadata("vitapes.progress", self._progress.record())
        self._writer.finish()
        self._file.close()
        tmp = Path(self._file.name)
        os.replace(tmp, tmp.with_name(tmp.name.removeprefix(".").removesuffix(".tmp")))
        self._writer, self._file, self._progress = None, None, _Progress()
        self._shards += 1

    # -- merging --------------------------------------------------------------------------------
    def merge(self) -> int:
        self.flush()
        files = self.files()
        if files == [self.out]:
            return int(self._records(self.out)["vitapes.progress"]["answers"])
        total = _Progress()
        tmp = self.out.with_name(f".{self.out.name}.tmp")
        with tmp.open("wb") as f:
            writer: Any = McapWriter(f)  # mcap's methods are not annotated
            writer.start(profile="ros2", library="vitapes predict-recording")
            channels: dict[str, int] = {}
            schemas: dict[tuple[str, bytes], int] = {}
            for path in files:
                total.add(self._records(path)["vitapes.progress"])
                _copy_messages(path, writer, channels, schemas)
            merged = [p.name for p in files if p != self.out]
            writer.add_metadata("vitapes", self.metadata)
            writer.add_metadata("vitapes.progress", {**total.record(), "merged": ",".join(merged)})
            writer.finish()
        os.replace(tmp, self.out)
        self._read.clear()
        shutil.rmtree(self.parts, ignore_errors=True)  # a crash before this: OUT's `merged` says what to drop
        return total.answers


class _Progress:
    """The counts a file's `vitapes.progress` record holds."""

    def __init__(self) -> None:
        self.answers = 0
        self.last_stamp: int | None = None
        self.copies: dict[str, int] = {}

    def answer(self, stamp_ns: int) -> None:
        self.answers, self.last_stamp = self.answers + 1, stamp_ns

    def copy(self, topic: str) -> None:
        self.copies[topic] = self.copies.get(topic, 0) + 1

    def add(self, record: Mapping[str, str]) -> None:
        self.answers += int(record.get("answers", 0))
        if record.get("last_stamp_ns"):
            self.last_stamp = max(int(record["last_stamp_ns"]), self.last_stamp or 0)
        for key, value in record.items():
            if key.startswith("copied:"):
                topic = key.removeprefix("copied:")
                self.copies[topic] = self.copies.get(topic, 0) + int(value)

    def record(self) -> dict[str, str]:
        counts = {f"copied:{topic}": str(n) for topic, n in self.copies.items()}
        return {"answers": str(self.answers), "last_stamp_ns": str(self.last_stamp or ""), **counts}


def _copy_messages(
    path: Path, writer: McapWriter, channels: dict[str, int], schemas: dict[tuple[str, bytes], int]
) -> None:
    """Every message of `path` into `writer` as it is (its schema and channel registered once)."""
    with path.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if channel.topic not in channels:
                key = (schema.name, schema.data) if schema is not None else ("", b"")
                if key not in schemas:
                    schemas[key] = writer.register_schema(key[0], schema.encoding if schema else "", key[1])
                channels[channel.topic] = writer.register_channel(channel.topic, channel.message_encoding, schemas[key])
            writer.add_message(
                channels[channel.topic], message.log_time, message.data, message.publish_time, sequence=message.sequence
            )


def _ros2_image(frame: Frame) -> dict[str, Any]:
    """The camera or tactile message as its ROS 2 type's fields (a ROS 1 header loses its seq)."""
    msg = frame.msg
    stamp = {"sec": int(msg.header.stamp.sec), "nanosec": int(msg.header.stamp.nanosec)}
    fields: dict[str, Any] = {"header": {"stamp": stamp, "frame_id": str(msg.header.frame_id)}}
    if frame.msgtype == COMPRESSED:
        return {**fields, "format": str(msg.format), "data": bytes(msg.data)}
    names = ("height", "width", "is_bigendian", "step")
    return {
        **fields,
        **{n: int(getattr(msg, n)) for n in names},
        "encoding": str(msg.encoding),
        "data": bytes(msg.data),
    }
