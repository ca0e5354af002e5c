"""service.api.auth: which binds count as loopback, and what the start-up log says of writes."""

from __future__ import annotations

import pytest

from service.api.auth import is_loopback, write_mode
from service.settings import Settings


@pytest.mark.parametrize(
    ("host", "loopback"),
    [
        ("127.0.0.1", True),
        ("127.0.0.53", True),
        ("::1", True),
        ("[::1]", True),
        ("localhost", True),
        ("0.0.0.0", False),
        ("::", False),
        ("10.1.2.3", False),
        ("example.org", False),
    ],
)
def test_loopback_binds(host: str, loopback: bool) -> None:
    assert is_loopback(host) is loopback


def test_the_write_mode_in_words() -> None:
    assert "loopback" in write_mode(Settings())
    assert "refused" in write_mode(Settings(host="0.0.0.0"))
    assert "VITAPES_OPEN_WRITES=true" in write_mode(Settings(host="0.0.0.0", open_writes=True))
    assert "need the API key" in write_mode(Settings(host="0.0.0.0", api_key="k"))
