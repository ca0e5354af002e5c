"""Request and response bodies of the HTTP API (pydantic); openapi.json is generated from these."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

TACTILE_B = ("base64 of the second tactile sensor's image (e.g. a gripper's jaw B); required exactly when "
             "the model declares 6 tactile channels (GET /model: architecture.tactile_channels, inputs.tactile_b), "
             "refused otherwise")


class ImagePair(BaseModel):
    model_config = ConfigDict(extra="forbid")
    visual: str = Field(description="base64 of an encoded JPEG/PNG/WebP/BMP camera image")
    tactile: str = Field(description="base64 of an encoded JPEG/PNG/WebP/BMP tactile (GelSight/DIGIT) image")
    tactile_b: str | None = Field(None, description=TACTILE_B)


class PredictRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    pairs: list[ImagePair] = Field(min_length=1, description="visual/tactile pairs, computed together")
    top_k: int = Field(3, ge=1, le=100, description="labels per head, best first")
    matches: int = Field(5, ge=0, le=100, description="nearest references per pair (0 = none)")
    include_embedding: bool = Field(False, description="return the L2-normalised embedding too")


class EmbedRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    pairs: list[ImagePair] = Field(min_length=1)


class LabelScore(BaseModel):
    label: str
    score: float = Field(description="softmax probability")


class MatchOut(BaseModel):
    id: str
    label: str
    similarity: float = Field(description="cosine similarity in [-1, 1]")


class PairResult(BaseModel):
    predictions: dict[str, list[LabelScore]] = Field(description="per head (category, hardness, texture)")
    matches: list[MatchOut]
    embedding: list[float] | None = None


class Timing(BaseModel):
    queue_ms: float = Field(description="time waiting in the batcher queue")
    inference_ms: float = Field(description="engine time of the batch this request rode in")
    total_ms: float = Field(description="from request arrival to response, server side")
    batch_size: int = Field(description="pairs in that batch (all requests together)")


class ModelRef(BaseModel):
    name: str
    version: str


class PredictResponse(BaseModel):
    model: ModelRef
    results: list[PairResult]
    timing: Timing


class EmbedResponse(BaseModel):
    model: ModelRef
    dim: int
    embeddings: list[list[float]]
    timing: Timing


class ReferenceIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    id: str = Field(min_length=1, max_length=200, pattern=r"^[A-Za-z0-9._:/-]+$")
    label: str = Field(min_length=1, max_length=200)
    visual: str = Field(description="base64 encoded image")
    tactile: str = Field(description="base64 encoded image")
    tactile_b: str | None = Field(None, description=TACTILE_B)


class ReferencesAdd(BaseModel):
    model_config = ConfigDict(extra="forbid")
    items: list[ReferenceIn] = Field(min_length=1)


class ReferenceOut(BaseModel):
    id: str
    label: str
    source: str = Field(description="'bundled' (from the model bundle) or 'runtime' (registered)")


class ReferencesList(BaseModel):
    model: ModelRef
    count: int
    items: list[ReferenceOut]


class ReferencesAdded(BaseModel):
    added: list[str]
    count: int


class ErrorBody(BaseModel):
    code: str = Field(description="stable machine-readable code, e.g. bad_image, queue_full")
    message: str = Field(description="what went wrong and what to fix")


class ErrorResponse(BaseModel):
    error: ErrorBody


class Health(BaseModel):
    status: str
    detail: dict[str, Any] | None = None
