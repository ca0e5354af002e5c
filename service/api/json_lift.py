"""Validating JSON bodies whose bulk is a few long strings (base64 images) without copying them.

Parsing a 52 MB body in one call holds the GIL for 40-100 ms (the event loop waits that long) and
copies every string into a Python str. Instead, each long string literal without escapes is cut out
of the body and replaced by a short token; the small remainder is validated by pydantic as usual;
the image fields then get views of the original bytes. Every lifted string must land in an image
field; otherwise (a long id, a label, a key) the body is validated whole, as before, so the rules
and the error messages are those of the schema either way.
"""

from __future__ import annotations

import secrets
from collections.abc import Iterable
from dataclasses import dataclass, field

LIFT_MIN_CHARS = 64 * 1024
FIND_WINDOW = 256 * 1024
MAX_LITERALS = 4096  # an image request has a few per pair; scanning millions in Python would be slow
QUOTE, BACKSLASH = 0x22, 0x5C


@dataclass
class Lifted:
    """The body with its long strings replaced by tokens, and the strings as views of the body."""

    skeleton: bytes
    prefix: str
    strings: dict[str, memoryview] = field(default_factory=dict)

    def take(self, value: str) -> str | memoryview | None:
        """The lifted string a token stands for (removed from the table), the value itself if it is
        not a token, or None for a token not seen (or used twice)."""
        if not value.startswith(self.prefix):
            return value
        return self.strings.pop(value, None)


def lift_long_strings(body: bytes | bytearray, min_chars: int = LIFT_MIN_CHARS) -> Lifted | None:
    """Cut long, escape-free string literals out of a JSON body; None if there are none (or the body
    is not well-formed JSON text as far as strings go: the schema's parse reports that)."""
    # Tokens are 32 letters and digits, so they pass the image fields' base64 pattern (schemas.py).
    prefix = f"lifted{secrets.token_hex(9)}"
    view = memoryview(body)
    out: list[bytes | bytearray] = []
    lifted = Lifted(b"", prefix)
    pos = 0
    for count, (start, end) in enumerate(_string_literals(body)):
        if count >= MAX_LITERALS:
            return None  # not the shape of an image request: pydantic's parse is faster at this
        if end - start - 1 < min_chars or _find(body, BACKSLASH, start, end) >= 0:
            continue
        token = f"{prefix}{len(lifted.strings):08d}"
        out += [body[pos:start], b'"', token.encode(), b'"']
        lifted.strings[token] = view[start + 1 : end]
        pos = end + 1
    if not lifted.strings:
        return None
    out.append(body[pos:])
    lifted.skeleton = b"".join(out)
    return lifted


def _find(body: bytes | bytearray, byte: int, start: int, end: int | None = None) -> int:
    """body.find(byte, start, end), in windows: one search over 13 MB would hold the GIL for
    milliseconds, and on a busy machine its thread may lose its core meanwhile."""
    end = len(body) if end is None else end
    for lo in range(start, end, FIND_WINDOW):
        found = body.find(byte, lo, min(lo + FIND_WINDOW, end))
        if found >= 0:
            return found
    return -1


def _string_literals(body: bytes | bytearray) -> Iterable[tuple[int, int]]:
    """(index of the opening quote, index of the closing quote) of each string literal, in order.
    Outside strings a quote can only open one; inside, one ends it unless an odd number of
    backslashes precede it."""
    pos = 0
    while (start := _find(body, QUOTE, pos)) >= 0:
        end = start
        while True:
            end = _find(body, QUOTE, end + 1)
            if end < 0:
                return  # unterminated: left to the schema's parse
            backslashes = 0
            while body[end - 1 - backslashes] == BACKSLASH:
                backslashes += 1
            if backslashes % 2 == 0:
                break
        yield start, end
        pos = end + 1
