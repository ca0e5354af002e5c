"""Shared test helpers: real encoded images, free ports, a real server process."""

from __future__ import annotations

import asyncio
import contextlib
import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import cv2
import httpx
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
T = TypeVar("T")


def encode(img_bgr: np.ndarray, ext: str = ".jpg", **params: int) -> bytes:
    flags: list[int] = []
    for k, v in params.items():
        flags += [getattr(cv2, k), v]
    ok, buf = cv2.imencode(ext, img_bgr, flags)
    assert ok
    return buf.tobytes()


def big_png(frame_bgr: np.ndarray, width: int = 1920, height: int = 1680) -> bytes:
    """A real frame enlarged and stored as an uncompressed PNG: about width x height x 3 bytes
    (the defaults give 9.7 MB, a legal image just under the 10 MiB limit)."""
    img = cv2.resize(frame_bgr, (width, height), interpolation=cv2.INTER_LINEAR)
    return encode(img, ".png", IMWRITE_PNG_COMPRESSION=0)


def proc_status_kib(pid: int, field: str) -> int:
    """A memory figure of /proc/<pid>/status in KiB: VmRSS (now) or VmHWM (peak)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(f"{field}:"):
            return int(line.split()[1])
    raise KeyError(field)


def open_fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ServerProcess:
    """`python -m service` as a real subprocess on a free 127.0.0.1 port."""

    def __init__(self, env: dict[str, str | None], log: Path, python: str = sys.executable) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        # gRPC off unless a test asks for it: servers of one run would contend for its one default port.
        base = {"VITAPES_HOST": "127.0.0.1", "VITAPES_PORT": str(self.port), "VITAPES_GRPC_PORT": "0"}
        # A value of None unsets the variable (VITAPES_MODEL_DIR for a server of the repository).
        full_env = {k: v for k, v in {**os.environ, **base, **env}.items() if v is not None}
        self.grpc_target = f"127.0.0.1:{full_env['VITAPES_GRPC_PORT']}"
        self.log_path = log
        self._log = log.open("wb")
        self.proc = subprocess.Popen(
            [python, "-m", "service"], cwd=ROOT, env=full_env, stdout=self._log, stderr=subprocess.STDOUT
        )

    def wait_ready(self, timeout: float = 90.0) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}:\n{self.log()}")
            try:
                if httpx.get(f"{self.url}/health/ready", timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise TimeoutError(f"server not ready after {timeout}s:\n{self.log()}")

    def log(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._log.close()
        return int(self.proc.returncode)


def wait_for(check: Callable[[], bool], timeout: float) -> bool:
    """Poll `check` every 20 ms until it holds or `timeout` seconds pass -> whether it held."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if check():
            return True
        time.sleep(0.02)
    return check()


def wait_until(condition: Callable[[], T | None | bool], *, timeout: float, what: str, interval: float = 0.05) -> T:
    """Poll `condition` until it returns something truthy, and return that; AssertionError naming
    `what` was awaited if `timeout` seconds pass first. A test waits on a condition this way, never
    with a fixed sleep: it goes on as soon as the condition holds, and fails saying what did not."""
    end = time.monotonic() + timeout
    while not (result := condition()):
        if time.monotonic() >= end:
            raise AssertionError(f"waited {timeout} s for {what}")
        time.sleep(interval)
    return result  # type: ignore[return-value]


async def wait_until_async(
    condition: Callable[[], T | None | bool], *, timeout: float, what: str, interval: float = 0.005
) -> T:
    """wait_until for a coroutine: the event loop runs (asyncio.sleep) between two polls."""
    end = time.monotonic() + timeout
    while not (result := condition()):
        if time.monotonic() >= end:
            raise AssertionError(f"waited {timeout} s for {what}")
        await asyncio.sleep(interval)
    return result  # type: ignore[return-value]


def peer_ports(pid: int, port: int) -> set[int]:
    """The remote ports of the TCP connections that process `pid` holds on its local `port` (IPv4):
    which client connections the server has accepted and not yet closed (Linux /proc)."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        with contextlib.suppress(OSError):  # an fd closed meanwhile
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
            if target.startswith("socket:["):
                inodes.add(target[len("socket:[") : -1])
    peers = set()
    for line in Path(f"/proc/{pid}/net/tcp").read_text().splitlines()[1:]:
        fields = line.split()
        local, remote, inode = fields[1], fields[2], fields[9]
        if inode in inodes and int(local.rsplit(":", 1)[1], 16) == port:
            peers.add(int(remote.rsplit(":", 1)[1], 16))
    return peers


def independent_preprocess(
    data: bytes,
    entry: dict,
    preprocess: dict,  # type: ignore[type-arg]
    reference: bytes | None = None,
) -> np.ndarray:
    """What a client who reads only manifest.json does; deliberately not
    vitapes_bundle.preprocess. With
    `reference` (a model fed difference frames: the sensor's no-contact frame, decoded alike) the
    difference is normalised."""
    img = independent_rgb(data, entry, preprocess)
    if reference is not None:
        img = img - independent_rgb(reference, entry, preprocess)
    img = (img / 255.0 - np.array(entry["mean"], np.float32)) / np.array(entry["std"], np.float32)
    return img.transpose(2, 0, 1)[None].astype(np.float32)


def trained_frame(bundle: Path, manifest: dict) -> bytes | None:  # type: ignore[type-arg]
    """The training sensor's no-contact frame, for a model fed difference frames; else None."""
    reference = manifest["preprocess"].get("tactile_reference")
    return (bundle / reference["frames"][reference["trained_on"]]).read_bytes() if reference else None


def independent_rgb(data: bytes, entry: dict, preprocess: dict) -> np.ndarray:  # type: ignore[type-arg]
    """Decoded and resized as preprocess.decode and .resize say, RGB: float32 on 0-255."""
    h, w = entry["size"]
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if preprocess.get("decode") == "jpeg-dct-scaled" and data[:3] == b"\xff\xd8\xff":
        # the README's rule: the largest of 8, 4, 2 by which the JPEG still covers the input in both axes
        factor = next((f for f in (8, 4, 2) if img.shape[1] >= f * w and img.shape[0] >= f * h), 1)
        flag = {
            8: cv2.IMREAD_REDUCED_COLOR_8,
            4: cv2.IMREAD_REDUCED_COLOR_4,
            2: cv2.IMREAD_REDUCED_COLOR_2,
            1: cv2.IMREAD_COLOR,
        }[factor]
        img = cv2.imdecode(np.frombuffer(data, np.uint8), flag | cv2.IMREAD_IGNORE_ORIENTATION)
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    interpolation = {"cv2.INTER_AREA": cv2.INTER_AREA, "cv2.INTER_LINEAR": cv2.INTER_LINEAR}[preprocess["resize"]]
    return cv2.resize(img, (w, h), interpolation=interpolation).astype(np.float32)
