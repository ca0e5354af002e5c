"""service.server's listener close: new connection attempts are dropped while the connections the
kernel already queued are still accepted, so closing the listener resets none of them."""

from __future__ import annotations

import socket
import sys

import pytest

from service.server import accept_queue_length, refuse_new_connections

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="socket filters and TCP_INFO are Linux's")


def test_queued_connections_are_kept_and_new_ones_dropped() -> None:
    with socket.create_server(("127.0.0.1", 0), backlog=8) as listener:
        address = listener.getsockname()
        queued = socket.create_connection(address, timeout=2)  # handshake done, not yet accepted
        assert accept_queue_length(listener) == 1
        assert refuse_new_connections(listener)
        late = socket.socket()
        late.settimeout(0.3)
        with pytest.raises(TimeoutError):  # its SYN is dropped: no handshake, no queue entry, no reset
            late.connect(address)
        late.close()
        assert accept_queue_length(listener) == 1
        accepted, _ = listener.accept()
        queued.sendall(b"ping")
        assert accepted.recv(4) == b"ping"  # the queued connection was kept whole
        assert accept_queue_length(listener) == 0
        accepted.close()
        queued.close()
