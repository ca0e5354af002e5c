"""bench.wire, the load generator's HTTP/1.1 client, against a small asyncio server that it cannot
tell from a real one at the byte level: keep-alive, a server-side close, an early answer."""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable

import pytest

from bench.wire import Pool, WireError, request_bytes

Handler = Callable[[asyncio.StreamReader, asyncio.StreamWriter], Awaitable[None]]


def _answer(status: int, body: bytes, close: bool = False) -> bytes:
    head = f"HTTP/1.1 {status} X\r\ncontent-length: {len(body)}\r\ncontent-type: application/json\r\n"
    if close:
        head += "connection: close\r\n"
    return (head + "\r\n").encode() + body


async def _read_request(reader: asyncio.StreamReader) -> bytes:
    head = await reader.readuntil(b"\r\n\r\n")
    lines = head.split(b"\r\n")
    length = next(int(line.split(b":")[1]) for line in lines if line.lower().startswith(b"content-length"))
    return await reader.readexactly(length)


async def _serve(handler: Handler, check: Callable[[str], Awaitable[None]]) -> None:
    server = await asyncio.start_server(handler, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    try:
        await check(f"http://127.0.0.1:{port}")
    finally:
        server.close()
        await server.wait_closed()


def test_keeps_the_connection_alive_and_parses_the_answer() -> None:
    connections = []

    async def handler(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        connections.append(writer)
        while True:
            try:
                body = await _read_request(reader)
            except asyncio.IncompleteReadError:
                return
            writer.write(_answer(200, b'{"echo": %d}' % len(body)))
            await writer.drain()

    async def check(url: str) -> None:
        pool = Pool(url)
        for n in (3, 5, 7):
            reply = await pool.send(pool.predict_request(b"x" * n))
            assert reply.status == 200
            assert reply.json() == {"echo": n}
        pool.close()

    asyncio.run(_serve(handler, check))
    assert len(connections) == 1  # all three on one keep-alive connection


def test_a_kept_alive_connection_closed_by_the_server_is_retried_once_on_a_fresh_one() -> None:
    served = []

    async def handler(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        await _read_request(reader)
        served.append(1)
        writer.write(_answer(200, b"{}"))
        await writer.drain()
        writer.close()  # an idle keep-alive timeout, without telling the client

    async def check(url: str) -> None:
        pool = Pool(url)
        assert (await pool.send(pool.predict_request(b"a"))).status == 200
        await asyncio.sleep(0.05)
        assert (await pool.send(pool.predict_request(b"b"))).status == 200
        pool.close()

    asyncio.run(_serve(handler, check))
    assert len(served) == 2


def test_a_fresh_connection_closed_without_an_answer_is_an_error() -> None:
    async def handler(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        await _read_request(reader)
        writer.close()

    async def check(url: str) -> None:
        pool = Pool(url)
        with pytest.raises(WireError, match="without an answer"):
            await pool.send(pool.predict_request(b"a"))

    asyncio.run(_serve(handler, check))


def test_an_early_answer_with_connection_close_is_read() -> None:
    async def handler(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        await reader.readuntil(b"\r\n\r\n")  # the head only: refused before the body, as under overload
        writer.write(_answer(503, b'{"error": "server_busy"}', close=True))
        await writer.drain()
        writer.close()

    async def check(url: str) -> None:
        pool = Pool(url)
        reply = await pool.send(pool.predict_request(b"z" * 1000))
        assert reply.status == 503
        assert reply.json()["error"] == "server_busy"

    asyncio.run(_serve(handler, check))


def test_request_bytes_declare_the_body_length() -> None:
    raw = request_bytes("127.0.0.1:8000", "/predict", b"{}")
    assert raw.startswith(b"POST /predict HTTP/1.1\r\nHost: 127.0.0.1:8000\r\n")
    assert b"Content-Length: 2\r\n" in raw
    assert raw.endswith(b"\r\n\r\n{}")
