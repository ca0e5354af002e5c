"""bench.wire, the load generator's HTTP/1.1 client, against a small asyncio server that it cannot
tell from a real one at the byte level: keep-alive, a server-side close, an early answer."""

from __future__ import annotations

import asyncio
import re
from collections.abc import Awaitable, Callable

import pytest

from bench.wire import Pool, WireError, request_bytes
from tests.helpers import wait_until_async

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
    closed = asyncio.Event()

    async def handler(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        await _read_request(reader)
        served.append(1)
        writer.write(_answer(200, b"{}"))
        await writer.drain()
        writer.close()  # an idle keep-alive timeout, without telling the client
        await writer.wait_closed()
        closed.set()

    async def check(url: str) -> None:
        pool = Pool(url)
        assert (await pool.send(pool.predict_request(b"a"))).status == 200
        await wait_until_async(closed.is_set, timeout=30, what="the server to close the kept-alive connection")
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


CHUNKED_HEAD = b"HTTP/1.1 200 X\r\ntransfer-encoding: chunked\r\ncontent-type: application/json\r\n\r\n"


def _chunked(chunks: list[bytes], trailer: bytes = b"") -> bytes:
    body = b"".join(b"%x;ext=1\r\n%s\r\n" % (len(c), c) for c in chunks)
    return CHUNKED_HEAD + body + b"0\r\n" + trailer + b"\r\n"


def test_a_chunked_answer_is_read_whole_and_the_next_answer_where_it_starts() -> None:
    connections = []

    async def handler(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        connections.append(writer)
        await _read_request(reader)
        answer = _chunked([b'{"echo": "', b"x" * 20, b'"}'], trailer=b"x-trailer: 1\r\n")
        for i in range(0, len(answer), 7):
            writer.write(answer[i : i + 7])  # split across reads, inside sizes and CRLFs too
            await writer.drain()
            await asyncio.sleep(0)  # paces the writes: each piece is read on its own
        await _read_request(reader)
        writer.write(_answer(200, b'{"second": true}'))
        await writer.drain()

    async def check(url: str) -> None:
        pool = Pool(url)
        assert (await pool.send(pool.predict_request(b"a"))).json() == {"echo": "x" * 20}
        assert (await pool.send(pool.predict_request(b"b"))).json() == {"second": True}
        pool.close()

    asyncio.run(_serve(handler, check))
    assert len(connections) == 1


def test_an_answer_with_neither_length_nor_chunks_runs_to_the_close() -> None:
    """RFC 9112 section 6.3: the body ends where the server closes; 204 and 304 have none at all."""
    served = []

    async def handler(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        body = await _read_request(reader)
        served.append(body)
        if body == b"empty":
            writer.write(b"HTTP/1.1 204 No Content\r\n\r\n")
            await writer.drain()
            await _read_request(reader)  # 204 keeps the connection: the next request comes on it
            served.append(b"kept")
        writer.write(b'HTTP/1.1 200 OK\r\ncontent-type: application/json\r\n\r\n{"until": "close"}')
        await writer.drain()
        writer.close()

    async def check(url: str) -> None:
        pool = Pool(url)
        reply = await pool.send(pool.predict_request(b"empty"))
        assert (reply.status, reply.body) == (204, b"")
        assert (await pool.send(pool.predict_request(b"next"))).json() == {"until": "close"}
        assert (await pool.send(pool.predict_request(b"fresh"))).json() == {"until": "close"}
        pool.close()

    asyncio.run(_serve(handler, check))
    assert served == [b"empty", b"kept", b"fresh"]


def test_a_chunked_answer_cut_off_is_an_error_and_not_sent_again() -> None:
    served = []

    async def handler(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        await _read_request(reader)
        served.append(1)
        writer.write(CHUNKED_HEAD + b"20\r\n{}")  # closed inside the first chunk
        await writer.drain()
        writer.close()

    async def check(url: str) -> None:
        pool = Pool(url)
        with pytest.raises(WireError, match="HTTP 200: the connection closed inside its chunked body"):
            await pool.send(pool.predict_request(b"a"))

    asyncio.run(_serve(handler, check))
    assert served == [1]


@pytest.mark.parametrize(
    ("answer", "message"),
    [
        (b"HTTP/1.1 200 OK\r\ntransfer-encoding: gzip, chunked\r\n\r\n", "transfer-encoding 'gzip, chunked'"),
        (b"HTTP/1.1 200 OK\r\ntransfer-encoding: chunked\r\n\r\nzz\r\n", "bad chunk-size line b'zz"),
        (b"HTTP/1.1 200 OK\r\ntransfer-encoding: chunked\r\n\r\n2\r\n{}XX", "2 bytes not followed by CRLF"),
    ],
)
def test_framing_that_cannot_be_read_is_an_error_naming_the_answer(answer: bytes, message: str) -> None:
    client_closed = asyncio.Event()

    async def handler(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        await _read_request(reader)
        writer.write(answer)
        await writer.drain()
        await reader.read()  # held open: the client, not a close, must end it
        client_closed.set()
        writer.close()

    async def check(url: str) -> None:
        pool = Pool(url)
        with pytest.raises(WireError, match=re.escape(message)):
            await pool.send(pool.predict_request(b"a"))
        await asyncio.wait_for(client_closed.wait(), 5)

    asyncio.run(_serve(handler, check))
