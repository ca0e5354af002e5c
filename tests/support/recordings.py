"""Robot recordings written with rosbags' own writers, as a recorder would: a ROS 1 bag, a ROS 2 bag
with SQLite or MCAP storage. A wrist camera and a GelSight sensor at different rates, their header
stamps a few ms off the ideal ones, each message logged a little after its stamp (a camera's
pipeline is slower than a tactile sensor's), the camera dropping frames now and then (the tactile
frames in such a gap have their nearest camera frame beyond the slop), and distractor topics (a
depth image, a status string) that predict-recording must leave alone. The images are the
repository's examples/ pairs: camera frames as JPEG or PNG files (CompressedImage) or their pixels
(Image, rgb8 or bgr8), tactile frames likewise.

    .venv/bin/python -m tests.support.recordings --kind ros2-mcap --tactile 2000 --out /tmp/long

writes a long one (the memory figures of docs/recordings.md)."""

from __future__ import annotations

import argparse
import random
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from tests.helpers import ROOT

EXAMPLES = sorted(p for p in (ROOT / "examples").iterdir() if (p / "visual.jpg").is_file())
CAMERA, TACTILE = "/wrist/image", "/gelsight/image"
DEPTH, STATUS = "/wrist/depth", "/robot/status"
IMAGE, COMPRESSED = "sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"
KINDS = ("ros1", "ros2-sqlite", "ros2-mcap")


@dataclass(frozen=True)
class Sent:
    """One camera or tactile message as written: its stamp, when it was logged, and what it shows."""

    topic: str
    stamp_ns: int
    log_ns: int
    example: int  # index into EXAMPLES
    encoding: str  # rgb8, bgr8, mono8, ... (Image) or jpeg, png (CompressedImage)

    def source(self) -> Path:
        return EXAMPLES[self.example] / ("visual.jpg" if self.topic == CAMERA else "tactile.png")

    def file(self) -> bytes:
        """The image as an encoded file whose decoded pixels are the message's: what /predict gets. A
        CompressedImage carries this file itself; an Image, the pixels."""
        path, compressed = self.source(), {"jpeg": ".jpg", "png": ".png"}.get(self.encoding)
        if path.suffix == compressed:
            return path.read_bytes()
        suffix = compressed or ".png"
        pixels = _bgr(path) if self.encoding != "mono8" else cv2.cvtColor(_bgr(path), cv2.COLOR_BGR2GRAY)
        ok, buf = cv2.imencode(suffix, pixels)  # PNG for raw pixels: lossless
        assert ok
        return buf.tobytes()


@dataclass(frozen=True)
class Plan:
    camera_hz: float = 15.0
    tactile_hz: float = 25.0
    tactile: int = 24  # tactile frames
    camera_type: str = COMPRESSED
    tactile_type: str = IMAGE
    seed: int = 7
    gaps: tuple[int, ...] = (5,)  # camera frames (by index) dropped, each with the one after it
    raw_encodings: tuple[str, ...] = ("rgb8", "bgr8")  # cycled over the raw messages
    compressed: tuple[str, ...] = ("jpeg",)  # cycled over the compressed messages


def plan_messages(plan: Plan) -> list[Sent]:
    """The camera and tactile messages of `plan`, in log-time order."""
    rng = random.Random(plan.seed)
    start = 1_700_000_000 * 10**9
    duration = plan.tactile / plan.tactile_hz
    sent: list[Sent] = []
    for i in range(int(duration * plan.camera_hz) + 2):
        if any(i in (g, g + 1) for g in plan.gaps):
            continue
        stamp = start + round(i * 1e9 / plan.camera_hz) + rng.randint(-4, 4) * 10**6  # a few ms off
        encoding = _encoding(plan.camera_type, i, plan)
        sent.append(Sent(CAMERA, stamp, stamp + 9 * 10**6 + rng.randint(0, 3) * 10**6, i % len(EXAMPLES), encoding))
    for j in range(plan.tactile):
        stamp = start + 5 * 10**6 + round(j * 1e9 / plan.tactile_hz) + rng.randint(-2, 2) * 10**6
        encoding = _encoding(plan.tactile_type, j, plan)
        sent.append(Sent(TACTILE, stamp, stamp + 2 * 10**6, (j * 5 + 1) % len(EXAMPLES), encoding))
    return sorted(sent, key=lambda s: (s.log_ns, s.topic))


def _encoding(msgtype: str, index: int, plan: Plan) -> str:
    options = plan.raw_encodings if msgtype == IMAGE else plan.compressed
    return options[index % len(options)]


def expected_pairs(sent: Sequence[Sent], slop_ms: float) -> dict[int, Sent | None]:
    """Each tactile stamp -> the camera message nearest to it within the slop (of two, the earlier),
    by brute force over the whole recording; None when there is none."""
    cameras = sorted((s for s in sent if s.topic == CAMERA), key=lambda s: s.stamp_ns)
    found: dict[int, Sent | None] = {}
    for t in (s for s in sent if s.topic == TACTILE):
        best = min(cameras, key=lambda c: (abs(c.stamp_ns - t.stamp_ns), c.stamp_ns))
        found[t.stamp_ns] = best if abs(best.stamp_ns - t.stamp_ns) <= slop_ms * 1e6 else None
    return found


@cache
def _bgr(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, path
    return img


def _pixels(path: Path, encoding: str) -> tuple[np.ndarray, int]:
    """The example's pixels in `encoding`, and how many channels they have."""
    bgr = _bgr(path)
    codes = {
        "rgb8": cv2.COLOR_BGR2RGB,
        "rgba8": cv2.COLOR_BGR2RGBA,
        "bgra8": cv2.COLOR_BGR2BGRA,
        "mono8": cv2.COLOR_BGR2GRAY,
    }
    if encoding == "bgr8":
        converted = bgr
    elif encoding in codes:
        converted = np.asarray(cv2.cvtColor(bgr, codes[encoding]))
    else:  # 16UC1 and the like: 2 bytes a pixel
        converted = np.zeros((*bgr.shape[:2], 2), np.uint8)
    return np.ascontiguousarray(converted), 1 if converted.ndim == 2 else converted.shape[2]


class _Messages:
    """Builds rosbags messages of one typestore (ROS 1 Noetic or ROS 2 Humble)."""

    def __init__(self, store: Any) -> None:
        self.store = store
        self.types = store.types

    def header(self, stamp_ns: int, frame_id: str) -> Any:
        time = self.types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
        fields = self.types["std_msgs/msg/Header"].__dataclass_fields__
        return self.types["std_msgs/msg/Header"](
            **({"seq": 0} if "seq" in fields else {}), stamp=time, frame_id=frame_id
        )

    def image(self, s: Sent) -> Any:
        header = self.header(s.stamp_ns, s.topic.strip("/").split("/")[0])
        if s.encoding in ("jpeg", "png"):
            return self.types[COMPRESSED](header=header, format=s.encoding, data=np.frombuffer(s.file(), np.uint8))
        pixels, channels = _pixels(s.source(), s.encoding)
        height, width = pixels.shape[:2]
        step = width * pixels.itemsize * (channels if pixels.ndim == 3 else 1) + 4  # padded rows, as some drivers do
        rows = np.zeros((height, step), np.uint8)
        rows[:, : step - 4] = pixels.reshape(height, -1)
        return self.types[IMAGE](
            header=header, height=height, width=width, encoding=s.encoding, is_bigendian=0, step=step,
            data=rows.reshape(-1),
        )  # fmt: skip

    def status(self, text: str) -> Any:
        return self.types["std_msgs/msg/String"](data=text)


def write_recording(path: Path, kind: str, plan: Plan, extra: Sequence[tuple[str, str, Sent]] = ()) -> list[Sent]:
    """`plan`'s messages, the distractor topics and `extra` ((topic, msgtype, message) written as well)
    into a recording of `kind` at `path`; returns the camera and tactile messages written."""
    from rosbags.typesys import Stores, get_typestore

    sent = plan_messages(plan)
    ros1 = kind == "ros1"
    build = _Messages(get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE))
    types = {CAMERA: plan.camera_type, TACTILE: plan.tactile_type, DEPTH: IMAGE, STATUS: "std_msgs/msg/String"}
    types.update({topic: msgtype for topic, msgtype, _ in extra})
    with _writer(path, kind) as writer:
        connections = {t: writer.add_connection(t, m, typestore=build.store) for t, m in types.items()}
        serialize = build.store.serialize_ros1 if ros1 else build.store.serialize_cdr
        for s in sent:
            writer.write(connections[s.topic], s.log_ns, serialize(build.image(s), types[s.topic]))
            if s.topic == CAMERA:  # a depth frame beside each camera frame, a status line now and then
                depth = Sent(DEPTH, s.stamp_ns, s.log_ns, s.example, "mono8")
                writer.write(connections[DEPTH], s.log_ns, serialize(build.image(depth), IMAGE))
                writer.write(connections[STATUS], s.log_ns + 1, serialize(build.status("ok"), types[STATUS]))
        for topic, msgtype, s in extra:
            writer.write(connections[topic], s.log_ns, serialize(build.image(s), msgtype))
    return sent


def _writer(path: Path, kind: str) -> Any:
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2

    if kind == "ros1":
        return Writer1(path)
    storage = {"ros2-sqlite": StoragePlugin.SQLITE3, "ros2-mcap": StoragePlugin.MCAP}[kind]
    return Writer2(path, version=9, storage_plugin=storage)


def recording_path(folder: Path, kind: str) -> Path:
    return folder / ("recording.bag" if kind == "ros1" else f"recording-{kind}")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m tests.support.recordings", description=__doc__)
    p.add_argument("--kind", choices=KINDS, default="ros2-mcap")
    p.add_argument("--tactile", type=int, default=2000, help="tactile frames (25 Hz; the camera at 15 Hz)")
    p.add_argument("--out", type=Path, required=True, help="the folder to write the recording into")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    path = recording_path(args.out, args.kind)
    gaps = tuple(range(5, int(args.tactile / 25 * 15), 40))  # a dropped pair of camera frames every 40
    sent = write_recording(path, args.kind, Plan(tactile=args.tactile, gaps=gaps))
    tactile, camera = (sum(s.topic == topic for s in sent) for topic in (TACTILE, CAMERA))
    print(f"{path}: {tactile} tactile and {camera} camera frames")


if __name__ == "__main__":
    main()
