"""A recording read with rosbags' AnyReader: a ROS 1 `.bag`, a ROS 2 bag folder (its metadata.yaml,
SQLite or MCAP storage) or a bare `.mcap` file, without a ROS install. Opening it checks that the
camera and the tactile topic are there and hold images; `frames()` then gives both topics' messages
in the recording's order (log time), deserialised, with their header stamps."""

from __future__ import annotations

import os
from collections.abc import Generator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Literal, Self

from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.interfaces import Connection
from rosbags.rosbag1 import ReaderError as Ros1ReaderError
from rosbags.rosbag2 import ReaderError as Ros2ReaderError

from service.client.recordings import RecordingError
from service.client.recordings.images import COMPRESSED, RAW

__all__ = ["EXPECTED", "Frame", "Recording"]

EXPECTED = "expected a ROS 1 .bag file, a ROS 2 bag folder (with its metadata.yaml) or an .mcap file"
IMAGE_TYPES = (RAW, COMPRESSED)
READ_ERRORS = (AnyReaderError, Ros1ReaderError, Ros2ReaderError)
Role = Literal["camera", "tactile"]


@dataclass(frozen=True)
class Frame:
    role: Role
    topic: str
    msgtype: str  # RAW or COMPRESSED
    stamp_ns: int  # header.stamp
    log_ns: int  # when the recorder wrote it
    msg: Any  # the deserialised message: header, and data with height/width/encoding/step, or format


class Recording:
    """`with Recording(path, camera, tactile) as rec: for frame in rec.frames(): ...`"""

    def __init__(self, path: str | os.PathLike[str], camera: str, tactile: str) -> None:
        self.path = Path(path)
        self.roles: dict[str, Role] = {camera: "camera", tactile: "tactile"}
        if camera == tactile:
            raise RecordingError(f"--camera and --tactile are both {camera}: they name two topics")
        _check_kind(self.path)
        self.reader = AnyReader([self.path])
        self.connections: list[Connection] = []

    def __enter__(self) -> Self:
        try:
            self.reader.open()
        except (*READ_ERRORS, OSError, ValueError) as exc:
            raise RecordingError(f"{self.path}: not a recording rosbags can read ({exc}); {EXPECTED}") from None
        try:
            self.connections = self._connections()
        except BaseException:
            self.reader.close()
            raise
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.reader.close()

    def _connections(self) -> list[Connection]:
        topics = {c.topic: c.msgtype for c in self.reader.connections}
        listed = ", ".join(f"{t} ({m})" for t, m in sorted(topics.items())) or "none"
        for topic, role in self.roles.items():
            if topic not in topics:
                raise RecordingError(f"{self.path} has no topic {topic} (--{role}); its topics: {listed}")
            if topics[topic] not in IMAGE_TYPES:
                raise RecordingError(
                    f"{topic} (--{role}) holds {topics[topic]}, which predict-recording does not read "
                    f"(it reads sensor_msgs/Image and sensor_msgs/CompressedImage)"
                )
        return [c for c in self.reader.connections if c.topic in self.roles]

    @property
    def start_ns(self) -> int:
        return int(self.reader.start_time)

    def count(self, topic: str) -> int:
        """Messages on `topic`, from the recording's index."""
        return sum(c.msgcount for c in self.connections if c.topic == topic)

    def topic(self, role: Role) -> str:
        return next(t for t, r in self.roles.items() if r == role)

    def frames(self) -> Generator[Frame, None, None]:
        """Both topics' messages in log-time order."""
        messages = self.reader.messages(connections=self.connections)
        while True:
            try:
                item = next(messages, None)
                if item is None:
                    return
                connection, log_ns, raw = item
                msg: Any = self.reader.deserialize(raw, connection.msgtype)
            except (*READ_ERRORS, OSError, ValueError) as exc:
                raise RecordingError(f"{self.path}: a message cannot be read ({exc})") from None
            stamp = msg.header.stamp
            role = self.roles[connection.topic]
            yield Frame(role, connection.topic, connection.msgtype, stamp.sec * 10**9 + stamp.nanosec, log_ns, msg)


def _check_kind(path: Path) -> None:
    if not path.exists():
        raise RecordingError(f"{path}: no such file or folder; {EXPECTED}")
    if path.is_dir() and not (path / "metadata.yaml").is_file():
        raise RecordingError(f"{path}: a folder without metadata.yaml, not a ROS 2 bag; {EXPECTED}")
    if path.is_file() and path.suffix not in (".bag", ".mcap", ".db3"):
        raise RecordingError(f"{path}: not a recording ({path.suffix or 'no'} suffix); {EXPECTED}")
