"""Lifting long strings out of JSON bodies: the same requests and errors as a whole-body parse."""

from __future__ import annotations

import base64
import json
import os
from typing import Any

import pytest

from service.api.json_lift import _string_literals, lift_long_strings
from service.api.parsing import json_images
from service.api.schemas import PredictRequest, ReferencesAdd
from service.errors import InvalidRequest


def _json_images(body: bytes, model: type, items: str) -> tuple[Any, list[tuple[Any, Any]]]:
    """service.api.parsing.json_images with each item's images as (visual, tactile)."""
    req, images = json_images(body, model, items)
    return req, [(it["visual"], it["tactile"]) for it in images]


def literals(body: bytes) -> list[bytes]:
    return [body[s + 1 : e] for s, e in _string_literals(body)]


def test_string_literals_respect_escapes() -> None:
    body = json.dumps({"a": 'x"y\\', "b\\\\": '\\"', "c": ""}).encode()
    assert [json.loads(b'"' + lit + b'"') for lit in literals(body)] == ["a", 'x"y\\', "b\\\\", '\\"', "c", ""]
    assert literals(b'{"open": "never closed') == [b"open"]


def images(n: int = 2, size: int = 100_000) -> list[str]:
    return [base64.b64encode(os.urandom(size)).decode() for _ in range(n)]


def parse(
    body: dict[str, Any], model: type = PredictRequest, items: str = "pairs"
) -> tuple[Any, list[tuple[Any, Any]]]:
    return _json_images(json.dumps(body).encode(), model, items)


def test_long_strings_are_lifted_and_given_back_as_views() -> None:
    v, t = images()
    body = json.dumps({"pairs": [{"visual": v, "tactile": t}], "top_k": 7}).encode()
    lifted = lift_long_strings(body)
    assert lifted is not None
    assert len(lifted.skeleton) < 200
    assert len(lifted.strings) == 2
    req, got = _json_images(body, PredictRequest, "pairs")
    assert req.top_k == 7
    assert [tuple(bytes(x) if isinstance(x, memoryview) else x for x in pair) for pair in got] == [
        (v.encode(), t.encode())
    ]
    assert all(isinstance(x, memoryview) for x in got[0])


def test_small_bodies_and_escaped_strings_are_parsed_whole() -> None:
    assert lift_long_strings(json.dumps({"pairs": [{"visual": "AAAA", "tactile": "AAAA"}]}).encode()) is None
    v, t = images()
    escaped = json.dumps({"pairs": [{"visual": v, "tactile": t}]}).replace("/", "\\/")  # as PHP writes JSON
    _, got = _json_images(escaped.encode(), PredictRequest, "pairs")
    assert got == [(v, t)]


def test_a_long_string_outside_the_image_fields_gets_the_schemas_own_error() -> None:
    v, t = images()
    item = {"id": "x" * 70_000, "label": "Rubber", "visual": v, "tactile": t}
    with pytest.raises(InvalidRequest) as info:
        parse({"items": [item]}, ReferencesAdd, "items")
    assert info.value.message == "items.0.id: String should have at most 200 characters"


def test_schema_errors_are_the_same_with_lifted_strings() -> None:
    [v] = images(1)
    with pytest.raises(InvalidRequest) as info:
        parse({"pairs": [{"visual": v}], "top_k": 0})
    locs = sorted(part.split(":")[0] for part in info.value.message.split("; "))
    assert locs == ["pairs.0.tactile", "top_k"]


def test_a_data_url_view_is_stripped_before_decoding() -> None:
    from service.api.parsing import b64_image
    from vitapes_bundle.preprocess import ImageLimits

    data = os.urandom(80_000)
    body = json.dumps(
        {
            "pairs": [
                {
                    "visual": "data:image/png;base64," + base64.b64encode(data).decode(),
                    "tactile": base64.b64encode(data).decode(),
                }
            ]
        }
    ).encode()
    _, got = _json_images(body, PredictRequest, "pairs")
    assert isinstance(got[0][0], memoryview)
    assert b64_image(got[0][0], "pairs[0].visual", ImageLimits(10**6)) == data
    assert b64_image(got[0][1], "pairs[0].tactile", ImageLimits(10**6)) == data


def test_a_body_of_many_strings_is_left_to_the_schema() -> None:
    from service.api.json_lift import MAX_LITERALS

    v, t = images()
    body = json.dumps({"pairs": [{"visual": v, "tactile": t}], "junk": [""] * (MAX_LITERALS + 1)}).encode()
    assert lift_long_strings(body) is None
