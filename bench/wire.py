"""A lean HTTP/1.1 client for load generation on loopback: keep-alive connections over asyncio
streams, each request's bytes built once, the response's status, headers and body read by hand.

Why not the project's client (httpx): on this 2-core machine the load generator shares the cores
with the server it measures, and httpx with pydantic response models costs about 3 ms of CPU per
request (`python -m bench.wire --compare 200`; docs/performance.md). Every millisecond the generator
spends is taken from the engine, and under overload an open-loop generator that falls behind its
schedule counts its own backlog as server latency. This client costs about 0.4 ms per request,
parsing the answer's JSON included; correctness of the API is the job of service/client/ and the tests, not of this.
Its framing is HTTP/1.1's all the same (RFC 9112 section 6.3: Content-Length, chunked, or to the close),
so that a server or proxy that changes how it frames an answer cannot silently shift every later answer
on the connection by a few bytes.
"""

from __future__ import annotations

import asyncio
import json
import re
import time
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlparse

_CHUNK_SIZE = re.compile(rb"[0-9A-Fa-f]+")


@dataclass(frozen=True)
class Reply:
    status: int
    body: bytes
    retry_after: str | None = None

    def json(self) -> Any:
        return json.loads(self.body)


class WireError(Exception):
    """The connection failed or closed before a whole response arrived."""


class _NothingBack(Exception):
    """The connection closed before any byte of the answer."""


def request_bytes(host: str, path: str, body: bytes, content_type: str = "application/json") -> bytes:
    head = (
        f"POST {path} HTTP/1.1\r\nHost: {host}\r\nContent-Type: {content_type}\r\n"
        f"Content-Length: {len(body)}\r\nAccept: application/json\r\n\r\n"
    )
    return head.encode("ascii") + body


class Connection:
    """One keep-alive connection; reopened transparently when the server closed it."""

    def __init__(self, host: str, port: int) -> None:
        self.host, self.port = host, port
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None

    async def _open(self) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
        if self._reader is None or self._writer is None or self._writer.is_closing():
            self._reader, self._writer = await asyncio.open_connection(self.host, self.port)
        return self._reader, self._writer

    async def send(self, raw: bytes) -> Reply:
        reused = self._reader is not None
        try:
            return await self._exchange(raw)
        except _NothingBack:
            if not reused:
                raise WireError("the server closed the connection without an answer") from None
            # A kept-alive connection that the server closed while it sat idle (its keep-alive
            # timeout): the request was never read, so it is sent again on a fresh connection.
            return await self.send(raw)

    async def _exchange(self, raw: bytes) -> Reply:
        reader, writer = await self._open()
        try:
            writer.write(raw)
            await writer.drain()
        except OSError:
            pass  # a server that answered early (503 before the body) and closed: its answer may be in our buffer
        try:
            return await self._read_reply(reader)
        except asyncio.IncompleteReadError as exc:
            self.close()
            if not exc.partial:
                raise _NothingBack from None
            raise WireError(f"the answer was cut off after {len(exc.partial)} bytes") from None
        except ConnectionResetError:
            self.close()
            raise _NothingBack from None
        except WireError:
            self.close()
            raise
        except (OSError, ValueError, IndexError, asyncio.LimitOverrunError) as exc:
            self.close()
            raise WireError(f"{type(exc).__name__}: {exc}") from None

    async def _read_reply(self, reader: asyncio.StreamReader) -> Reply:
        status, headers = _parse_head(await reader.readuntil(b"\r\n\r\n"))
        framing = _framing(status, headers)
        try:
            body = await _read_body(reader, framing, headers)
        except asyncio.IncompleteReadError:
            # After the head: never "nothing back", which would send the request a second time.
            raise WireError(f"HTTP {status}: the connection closed inside its {framing} body") from None
        if framing == "close" or headers.get("connection", "").lower() == "close":
            self.close()
        return Reply(status, body, headers.get("retry-after"))

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
        self._reader = self._writer = None


def _parse_head(head: bytes) -> tuple[int, dict[str, str]]:
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split(" ", 2)[1])
    headers = {}
    for line in lines[1:]:
        name, _, value = line.partition(":")
        if name:
            headers[name.strip().lower()] = value.strip()
    return status, headers


def _framing(status: int, headers: dict[str, str]) -> str:
    """How the answer's body ends, in RFC 9112's order (section 6.3): none for 1xx, 204 and 304,
    Transfer-Encoding over Content-Length, and with neither the body runs to the server's close."""
    if status < 200 or status in (204, 304):
        return "none"
    coding = headers.get("transfer-encoding")
    if coding is not None:
        if coding.lower() != "chunked":
            raise WireError(f"HTTP {status} with transfer-encoding {coding!r}: this client reads only chunked")
        return "chunked"
    return "length" if "content-length" in headers else "close"


async def _read_body(reader: asyncio.StreamReader, framing: str, headers: dict[str, str]) -> bytes:
    if framing == "length":
        return await reader.readexactly(int(headers["content-length"]))
    if framing == "chunked":
        return await _read_chunked(reader)
    if framing == "close":
        return await reader.read()
    return b""


async def _read_chunked(reader: asyncio.StreamReader) -> bytes:
    """Chunks (hex size, optional extensions, data, CRLF) up to the zero-size one, then the trailer
    section up to its empty line, so that the next answer on the connection starts where it should."""
    parts = []
    while True:
        size = await reader.readuntil(b"\r\n")
        digits = size.split(b";", 1)[0].strip()
        if not _CHUNK_SIZE.fullmatch(digits):
            raise WireError(f"a chunked body with a bad chunk-size line {size[:40]!r}")
        if not (n := int(digits, 16)):
            break
        parts.append(await reader.readexactly(n))
        if await reader.readexactly(2) != b"\r\n":
            raise WireError(f"a chunk of {n} bytes not followed by CRLF")
    while await reader.readuntil(b"\r\n") != b"\r\n":
        pass  # a trailer field: nothing here uses one
    return b"".join(parts)


class Pool:
    """Connections handed out one request at a time; as many as requests in flight."""

    def __init__(self, url: str) -> None:
        parsed = urlparse(url)
        self.host = parsed.hostname or "127.0.0.1"
        self.port = parsed.port or 80
        self.host_header = parsed.netloc
        self._idle: list[Connection] = []

    def predict_request(self, body: bytes) -> bytes:
        return request_bytes(self.host_header, "/predict", body)

    async def send(self, raw: bytes) -> Reply:
        conn = self._idle.pop() if self._idle else Connection(self.host, self.port)
        try:
            reply = await conn.send(raw)
        except BaseException:
            conn.close()
            raise
        self._idle.append(conn)
        return reply

    def close(self) -> None:
        for conn in self._idle:
            conn.close()
        self._idle.clear()


async def _compare(url: str, bodies: list[bytes], n: int) -> dict[str, float]:
    """Client CPU per request: this client against httpx + the project's client, interleaved."""
    import httpx

    from service.client import AsyncVitapesClient

    pool = Pool(url)
    raws = [pool.predict_request(b) for b in bodies]
    cpu = {"wire": 0.0, "httpx": 0.0}
    async with AsyncVitapesClient(http=httpx.AsyncClient(base_url=url, timeout=60)) as client:
        for i in range(n):
            t = time.process_time()
            reply = await pool.send(raws[i % len(raws)])
            reply.json()
            cpu["wire"] += time.process_time() - t
            t = time.process_time()
            await client.predict_encoded(bodies[i % len(bodies)])
            cpu["httpx"] += time.process_time() - t
    pool.close()
    return {k: round(v / n * 1000, 3) for k, v in cpu.items()}


def main(argv: list[str] | None = None) -> int:
    import argparse
    from pathlib import Path

    from bench.payloads import EXAMPLES, find_pairs, predict_bodies

    p = argparse.ArgumentParser(
        prog="python -m bench.wire", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--url", default="http://127.0.0.1:8000")
    p.add_argument("--images", default=None)
    p.add_argument("--compare", type=int, default=200, help="requests per client, interleaved")
    args = p.parse_args(argv)
    bodies = predict_bodies(find_pairs(Path(args.images) if args.images else EXAMPLES), 1)
    per_request = asyncio.run(_compare(args.url, bodies, args.compare))
    print(json.dumps({"client_cpu_ms_per_request": per_request, "requests": args.compare}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
