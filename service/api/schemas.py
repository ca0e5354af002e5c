"""Request and response bodies of the HTTP API (pydantic); openapi.json is generated from these. The
answers the client parses too are defined in service/protocol/answers.py (pydantic only, so the
client installs light) and re-exported here: the server's code imports every body from this module."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Query
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, Strict

from service.protocol.answers import EmbedResponse as EmbedResponse
from service.protocol.answers import Health as Health
from service.protocol.answers import LabelScore as LabelScore
from service.protocol.answers import MatchOut as MatchOut
from service.protocol.answers import ModelRef as ModelRef
from service.protocol.answers import PairResult as PairResult
from service.protocol.answers import PredictResponse as PredictResponse
from service.protocol.answers import ReferenceOut as ReferenceOut
from service.protocol.answers import ReferencesAdded as ReferencesAdded
from service.protocol.answers import ReferencesList as ReferencesList
from service.protocol.answers import Timing as Timing
from service.serving.lanes import LaneName
from vitapes_bundle.sensors import SENSOR_NAME_PATTERN

# Padded standard base64 with at least one quantum, optionally behind a data: URL prefix: what
# service.api.parsing.b64_image decodes. Strings too long for the schema's pass (service.api.json_lift)
# are checked by that decoder instead, with the same 422.
BASE64_PATTERN = r"^(?:data:[^,]*,)?(?:[A-Za-z0-9+/]{4})*(?:[A-Za-z0-9+/]{2}==|[A-Za-z0-9+/]{3}=|[A-Za-z0-9+/]{4})$"


REFERENCE_ID_PATTERN = r"^[A-Za-z0-9._:/-]+$"  # bundled ids are paths such as leather/20220602_005339/0010087000
# An 8x8 two-colour PNG: the example of every image field, so "Try it out" in /docs gets an answer.
EXAMPLE_PNG = (
    "iVBORw0KGgoAAAANSUhEUgAAAAgAAAAICAIAAABLbSncAAAAG0lEQVQI12M8UaHBgA0wMeAApEsw2mw5QWs7AMWnAy/xXE19AAAAAElFTkSuQmCC"
)
# Request bodies are validated strictly, as JSON Schema reads them: 0 is not a boolean, "3" not an
# integer; but 3.0 is an integer (JsonInt).
REQUEST = ConfigDict(extra="forbid", strict=True)


def _integral_float(value: Any) -> Any:
    return int(value) if isinstance(value, float) and value.is_integer() else value


JsonInt = Annotated[int, Strict(), BeforeValidator(_integral_float)]


def base64_image(what: str) -> Any:
    return Field(
        min_length=4,
        pattern=BASE64_PATTERN,
        examples=[EXAMPLE_PNG],
        description=f"base64 of an encoded JPEG/PNG/WebP/BMP {what} (a data: URL prefix is allowed)",
    )


TACTILE_B = (
    "base64 of the second tactile sensor's image (e.g. a gripper's jaw B); required exactly when "
    "the model declares 6 tactile channels (GET /model: architecture.tactile_channels, inputs.tactile_b), "
    "refused otherwise"
)


SENSOR = (
    "the tactile sensor that took `tactile`, for a model fed difference frames (GET /model: "
    "preprocess.tactile_reference): its no-contact frame is subtracted (GET /model: sensors lists the "
    "names); left out, the sensor the model was trained on. Refused by a model that takes frames as they are"
)
SENSOR_FIELD = Field(None, pattern=SENSOR_NAME_PATTERN, description=SENSOR, examples=["gelsight_mini"])
PREPARED_FIELD = Field(
    False,
    description="every image is already at the model's input size, decoded and resized as GET /model's "
    "preprocess declares and sent as an 8-bit PNG (vitapes_bundle.preprocess.prepare_png; the typed client "
    "does this where it has OpenCV): the server checks each image's size and depth (400 not_prepared names "
    "the size it expects) and does not resize",
)


class ImagePair(BaseModel):
    model_config = REQUEST
    visual: Annotated[str, base64_image("camera image")]
    tactile: Annotated[str, base64_image("tactile (GelSight/DIGIT) image")]
    tactile_b: Annotated[str, base64_image("second tactile image (jaw B)")] | None = Field(None, description=TACTILE_B)
    sensor: str | None = SENSOR_FIELD


MODEL_NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$"
MODEL_FIELD = Field(
    None,
    pattern=MODEL_NAME_PATTERN,
    description="the model to compute with (GET /models lists them); left out, the server's default model",
    examples=["vitapes-tag-synth"],
)
VERSION_FIELD = Field(
    None,
    max_length=128,
    description="the model version that must compute it (else 404 unknown_model); left out, the one served",
)


# The same two as query parameters, for the endpoints that read no body (and for /predict's URL).
MODEL_QUERY = Query(None, pattern=MODEL_NAME_PATTERN, description="the model; left out, the server's default model")
VERSION_QUERY = Query(None, max_length=128, description="the model version that must be served (else 404)")


class PredictRequest(BaseModel):
    model_config = REQUEST
    model: str | None = MODEL_FIELD
    version: str | None = VERSION_FIELD
    pairs: list[ImagePair] = Field(min_length=1, description="visual/tactile pairs, computed together")
    top_k: JsonInt = Field(3, ge=1, le=100, description="labels per head, best first")
    matches: JsonInt = Field(5, ge=0, le=100, description="nearest references per pair (0 = none)")
    include_embedding: bool = Field(False, description="return the L2-normalised embedding too")
    prepared: bool = PREPARED_FIELD


class StreamFrame(PredictRequest):
    """One message of the WebSocket /stream: a /predict body with an id, answered with that id."""

    id: str | JsonInt | None = Field(None, description="echoed in the frame's answer")
    priority: LaneName | None = Field(
        None, description="the batcher's lane; left out, the stream's (`?priority=`, else bulk)"
    )


class EmbedRequest(BaseModel):
    model_config = REQUEST
    model: str | None = MODEL_FIELD
    version: str | None = VERSION_FIELD
    pairs: list[ImagePair] = Field(min_length=1)
    prepared: bool = PREPARED_FIELD


class ReferenceIn(BaseModel):
    model_config = REQUEST
    id: str = Field(min_length=1, max_length=200, pattern=REFERENCE_ID_PATTERN)
    label: str = Field(min_length=1, max_length=200)
    visual: Annotated[str, base64_image("camera image")]
    tactile: Annotated[str, base64_image("tactile image")]
    tactile_b: Annotated[str, base64_image("second tactile image")] | None = Field(None, description=TACTILE_B)
    sensor: str | None = SENSOR_FIELD


class ReferencesAdd(BaseModel):
    model_config = REQUEST
    model: str | None = MODEL_FIELD
    version: str | None = VERSION_FIELD
    items: list[ReferenceIn] = Field(min_length=1)


class ErrorBody(BaseModel):
    code: str = Field(description="stable machine-readable code, e.g. bad_image, queue_full")
    message: str = Field(description="what went wrong and what to fix")


class ErrorResponse(BaseModel):
    error: ErrorBody
