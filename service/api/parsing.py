"""Request bodies -> the validated request and each pair's encoded image bytes.

JSON carries base64 images in a list (`pairs`, or `items` for references); multipart carries one
pair as files. Nothing here decodes pixels: that comes after admission (service.serving.request_path).
The rules are the schema's (service.api.schemas), for both content types: a multipart text field is
read as its JSON literal and validated strictly, so `include_embedding=0` is refused as it would
be in JSON.
"""

from __future__ import annotations

import binascii
import contextlib
import dataclasses
import json
from collections.abc import AsyncIterator
from typing import Any

import pybase64
from fastapi import Request
from pydantic import BaseModel, ValidationError
from starlette.datastructures import FormData, UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.api.json_lift import lift_long_strings
from service.api.offload import read_body, run_sized
from service.api.schemas import EmbedRequest, ImagePair, PredictRequest, ReferencesAdd, StreamFrame
from service.errors import InvalidRequest, TooManyPairs, UnsupportedMediaType, invalid
from service.serving.endpoint import ModelRef
from service.serving.endpoints.pairs import PairRequest
from service.serving.endpoints.references import NewReferences
from service.serving.preprocessor import RawPair
from service.settings import Settings
from vitapes_bundle.preprocess import ImageLimits

# The image fields of one pair, in the order RawPair takes them; `tactile_b` (the second sensor of
# a 6-channel bundle) may be absent here, and the Preprocessor checks it against the bundle.
IMAGE_FIELDS = ("visual", "tactile")
OPTIONAL_IMAGE_FIELDS = ("tactile_b",)
# The multipart text fields each request model takes besides its images; `sensor` is the pair's.
FORM_OPTIONS = ("model", "version", "top_k", "matches", "include_embedding", "prepared")
TEXT_OPTIONS = ("model", "version")
PAIR_TEXT_FIELDS = ("sensor",)
# A placeholder pair for validating a multipart request's options (its files are checked apart).
_PLACEHOLDER = dict.fromkeys(IMAGE_FIELDS, "AAAA")

Images = dict[str, str | memoryview]


def b64_image(text: str | memoryview, where: str, limits: ImageLimits) -> bytes:
    """base64 (optionally a data: URL), as text or as a view of the request body's bytes -> bytes;
    the size limit is checked before decoding. Not base64 is a schema violation (422, as the
    schema's pattern says); it gets here only for strings too long for the schema's pass."""
    text = _strip_data_url(text)
    limits.check_bytes(max(0, len(text) * 3 // 4 - 3), where, qualifier="about ")  # before decoding it
    try:
        # SIMD: far less time with the GIL held than the stdlib's decoder (docs/api.md)
        data = pybase64.b64decode(text, validate=True)
    except (binascii.Error, ValueError):
        raise InvalidRequest(f"{where}: not valid base64 (padded, standard alphabet)") from None
    if not data:
        raise InvalidRequest(f"{where}: the image string is empty")
    return data


def _strip_data_url(text: str | memoryview) -> str | memoryview:
    if isinstance(text, str):
        return text.partition(",")[2] if text.startswith("data:") else text
    head = bytes(text[:256])  # "data:image/png;base64," and the like are short
    comma = head.find(b",")
    return text[comma + 1 :] if head.startswith(b"data:") and comma >= 0 else text


def content_type(request: Request) -> str:
    return request.headers.get("content-type", "").split(";")[0].strip().lower()


def body_errors(exc: ValidationError) -> InvalidRequest:
    """A body that does not match its schema, in words (422 on HTTP, INVALID_ARGUMENT on gRPC)."""
    return invalid(exc.errors())


def validate_json(model: type[BaseModel], body: bytes | bytearray) -> Any:
    try:
        return model.model_validate_json(body)
    except ValidationError as exc:
        raise body_errors(exc) from None


def json_images(body: bytes | bytearray, model: type[BaseModel], items: str) -> tuple[Any, list[Images]]:
    """Validate a JSON body whose list `items` holds base64 image strings -> the request and each
    item's images by field. Long strings are not copied (json_lift)."""
    lifted = lift_long_strings(body)
    if lifted is not None:
        req = validate_json(model, lifted.skeleton)
        taken = [{f: lifted.take(getattr(it, f)) for f in _given(it)} for it in getattr(req, items)]
        if not lifted.strings and all(v is not None for it in taken for v in it.values()):
            return req, taken  # type: ignore[return-value]  # None was ruled out just above
    req = validate_json(model, body)  # a long string outside the image fields: the schema sees all
    return req, [{f: getattr(it, f) for f in _given(it)} for it in getattr(req, items)]


def _given(item: Any) -> tuple[str, ...]:
    """The image fields an item carries: the required ones, and each optional one that is set."""
    return IMAGE_FIELDS + tuple(f for f in OPTIONAL_IMAGE_FIELDS if getattr(item, f, None) is not None)


def decode_items(
    images: list[Images], items: str, limits: ImageLimits, sensors: list[str | None] | None = None
) -> list[RawPair]:
    """base64 -> bytes per image; errors name the item and field (`pairs[1].tactile`)."""
    sensors = sensors or [None] * len(images)
    return [
        RawPair(**{f: b64_image(s, f"{items}[{i}].{f}", limits) for f, s in it.items()}, sensor=sensor)
        for i, (it, sensor) in enumerate(zip(images, sensors, strict=True))
    ]


def json_pairs(
    body: bytes | bytearray, model: type[BaseModel], items: str, settings: Settings, max_pairs: int | None
) -> tuple[list[RawPair], Any]:
    """Validate, check the pair count, then base64-decode (in the parsing thread for large bodies)."""
    req, images = json_images(body, model, items)
    if max_pairs is not None and len(images) > max_pairs:
        raise TooManyPairs(f"{len(images)} pairs in one request; the limit is {max_pairs}")
    sensors = [getattr(it, "sensor", None) for it in getattr(req, items)]
    return decode_items(images, items, settings.image_limits(), sensors), req


async def read_json_pairs(
    request: Request, settings: Settings, model: type[BaseModel], items: str = "pairs", max_pairs: int | None = None
) -> tuple[list[RawPair], Any]:
    body = await read_body(request)
    return await run_sized(len(body), json_pairs, body, model, items, settings, max_pairs)


async def _form_file(form: Any, name: str, limits: ImageLimits) -> bytes:
    item = form.get(name)
    if not isinstance(item, UploadFile):
        raise invalid([{"loc": (name,), "msg": "Field required (a file part)"}])
    data = await item.read(limits.max_bytes + 1)
    limits.check_bytes(len(data), f"pairs[0].{name}", qualifier="at least ")
    return data


def _literal(text: str) -> Any:
    """A form field's text as the JSON value it spells ("3" -> 3, "true" -> True), else the text."""
    try:
        return json.loads(text)
    except ValueError:
        return text


def form_options(model: type[BaseModel]) -> tuple[str, ...]:
    """The text fields a multipart request for `model` may carry."""
    return tuple(k for k in FORM_OPTIONS if k in model.model_fields)


def form_request(model: type[BaseModel], fields: dict[str, str]) -> Any:
    """The request model from a multipart form's text fields, validated as JSON would be (the
    models are strict: no "0" for false)."""
    # Names are text whatever they spell (a version "2"); the rest are read as the JSON they spell.
    options = {k: fields[k] if k in TEXT_OPTIONS else _literal(fields[k]) for k in form_options(model) if k in fields}
    try:
        return model.model_validate({"pairs": [_PLACEHOLDER], **options})
    except ValidationError as exc:
        raise body_errors(exc) from None


def form_sensor(fields: dict[str, str]) -> str | None:
    """The multipart `sensor` text field, checked as the JSON schema checks a pair's `sensor`."""
    if "sensor" not in fields:
        return None
    try:
        return ImagePair.model_validate({**_PLACEHOLDER, "sensor": fields["sensor"]}).sensor
    except ValidationError as exc:
        raise invalid([{**e, "loc": ("sensor",)} for e in exc.errors()]) from None


@contextlib.asynccontextmanager
async def _form(request: Request) -> AsyncIterator[FormData]:
    """The parsed multipart form; a body that is not one (or has more parts than the schema's
    fields) is a schema violation, 422, where Starlette would answer 400."""
    limit = len(IMAGE_FIELDS) + len(OPTIONAL_IMAGE_FIELDS) + len(FORM_OPTIONS) + len(PAIR_TEXT_FIELDS)
    try:
        form = await request.form(max_files=limit, max_fields=limit)
    except StarletteHTTPException as exc:
        raise InvalidRequest(f"multipart body: {exc.detail}") from None
    try:
        yield form
    finally:
        await form.close()


async def read_pairs(
    request: Request, settings: Settings, model: type[PredictRequest] | type[EmbedRequest]
) -> PairRequest:
    """JSON with base64 images, or multipart with one pair's image files."""
    ctype = content_type(request)
    if ctype == "application/json":
        pairs, req = await read_json_pairs(request, settings, model, max_pairs=settings.max_pairs_per_request)
        return pair_request(pairs, req)
    if ctype == "multipart/form-data":
        async with _form(request) as form:
            known = IMAGE_FIELDS + OPTIONAL_IMAGE_FIELDS + PAIR_TEXT_FIELDS + form_options(model)
            unknown = sorted(set(form) - set(known))
            if unknown:
                raise InvalidRequest(
                    f"multipart field {unknown[0]!r} is not one of this endpoint's: {', '.join(known)}"
                )
            present = IMAGE_FIELDS + tuple(f for f in OPTIONAL_IMAGE_FIELDS if f in form)
            files = {f: await _form_file(form, f, settings.image_limits()) for f in present}
            fields = {k: v for k, v in form.items() if isinstance(v, str)}
        return pair_request([RawPair(**files, sensor=form_sensor(fields))], form_request(model, fields))
    raise UnsupportedMediaType(
        f"content type {ctype or '(none)'!r} is not supported; send application/json or multipart/form-data"
    )


def pair_request(pairs: list[RawPair], req: PredictRequest | EmbedRequest) -> PairRequest:
    """The typed request the endpoints take, from a validated body (a stream's frame too)."""
    model = ModelRef(req.model, req.version)
    if isinstance(req, EmbedRequest):
        return PairRequest(pairs, model, prepared=req.prepared)
    options = PairRequest(pairs, model, req.top_k, req.matches, req.include_embedding, prepared=req.prepared)
    if isinstance(req, StreamFrame):
        return dataclasses.replace(options, priority=req.priority, id=req.id)
    return options


def stream_frame(data: bytes, settings: Settings) -> PairRequest:
    """A stream's message: a /predict JSON body with the frame's `id` (and optionally `priority`)."""
    pairs, req = json_pairs(data, StreamFrame, "pairs", settings, settings.max_pairs_per_request)
    return pair_request(pairs, req)


async def read_references(request: Request, settings: Settings) -> NewReferences:
    """POST /references: JSON only (a registration is many pairs, each with its id and label)."""
    if content_type(request) != "application/json":
        raise UnsupportedMediaType("POST /references takes application/json")
    pairs, req = await read_json_pairs(request, settings, ReferencesAdd, items="items")
    ids, labels = [it.id for it in req.items], [it.label for it in req.items]
    return NewReferences(pairs, ids, labels, ModelRef(req.model, req.version))
