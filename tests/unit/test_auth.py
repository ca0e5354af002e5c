"""service.api.auth: which binds count as loopback, which keys are accepted, and what the start-up
log says of them."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from service.api.auth import accepted_keys, check_authorization, check_key, is_loopback, short_keys, write_mode
from service.errors import Forbidden, Unauthorized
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
    assert "writes need an API key (1 accepted)" in write_mode(Settings(host="0.0.0.0", api_key="k"))


def test_keys_from_both_settings_blanks_dropped() -> None:
    settings = Settings(api_key="first-key", api_keys=" second-key, ,third-key-long-enough ")
    assert accepted_keys(settings) == [b"first-key", b"second-key", b"third-key-long-enough"]
    assert short_keys(settings) == 2
    assert "writes need an API key (3 accepted)" in write_mode(settings)
    assert "first-key" not in write_mode(settings)


def test_any_accepted_key_passes_and_others_fail() -> None:
    keys = [b"old-key", b"new-key"]
    for token in ("old-key", "new-key"):
        check_key(token, keys)
        check_authorization(f"Bearer {token}", keys)
        check_authorization(f"bearer {token}", keys)  # the scheme's name is case-insensitive
    with pytest.raises(Forbidden):
        check_key("old-ke", keys)
    with pytest.raises(Unauthorized):
        check_key(None, keys)
    for header in (None, "", "Basic old-key", "Bearer", "old-key"):
        with pytest.raises(Unauthorized):
            check_authorization(header, keys)


def test_scope_all_needs_a_key() -> None:
    with pytest.raises(ValidationError, match="api_key_scope=all needs"):
        Settings(api_key_scope="all")
    assert "every endpoint" in write_mode(Settings(api_key_scope="all", api_keys="a-key"))
