"""The JSON bodies of /predict, /embed, /references and of a /stream message, as bytes or text."""

from __future__ import annotations

import base64
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from service.client.values import Frame, Image, Pair, Reference


def read_image(image: Image) -> bytes:
    """The encoded bytes of `image` (read from its file when it is a path)."""
    return image if isinstance(image, bytes) else Path(image).read_bytes()


def _b64(image: Image) -> str:
    return base64.b64encode(read_image(image)).decode("ascii")


def _pair_json(pair: Pair | Reference) -> dict[str, str]:
    item = {"visual": _b64(pair.visual), "tactile": _b64(pair.tactile)}
    if pair.tactile_b is not None:
        item["tactile_b"] = _b64(pair.tactile_b)
    if pair.sensor is not None:
        item["sensor"] = pair.sensor
    return item


def one_pair(visual: Image, tactile: Image, tactile_b: Image | None, sensor: str | None) -> list[Pair]:
    return [Pair(visual, tactile, tactile_b, sensor)]


def predict_body(
    pairs: Sequence[Pair], top_k: int = 3, matches: int = 5, include_embedding: bool = False, prepared: bool = False
) -> bytes:
    """The JSON body of POST /predict for `pairs` (encode once, send many times: load generators).
    `prepared`: the pairs' images were made by service/client/preparing.py (the field is sent only then)."""
    body: dict[str, Any] = {
        "pairs": [_pair_json(p) for p in pairs],
        "top_k": top_k,
        "matches": matches,
        "include_embedding": include_embedding,
    }
    if prepared:
        body["prepared"] = True
    return json.dumps(body).encode()


def embed_body(pairs: Sequence[Pair], prepared: bool = False) -> bytes:
    """The JSON body of POST /embed."""
    body: dict[str, Any] = {"pairs": [_pair_json(p) for p in pairs]}
    if prepared:
        body["prepared"] = True
    return json.dumps(body).encode()


def references_body(items: Sequence[Reference]) -> bytes:
    """The JSON body of POST /references."""
    return json.dumps({"items": [{"id": it.id, "label": it.label, **_pair_json(it)} for it in items]}).encode()


def stream_message(
    frame_id: int, frame: Frame, top_k: int, matches: int, include_embedding: bool, priority: str | None
) -> str:
    """One /stream message: a /predict body with an `id` (and a `priority`, if given)."""
    pairs = [frame] if isinstance(frame, Pair) else list(frame)
    body: dict[str, Any] = json.loads(predict_body(pairs, top_k, matches, include_embedding))
    body["id"] = frame_id
    if priority is not None:
        body["priority"] = priority
    return json.dumps(body)
