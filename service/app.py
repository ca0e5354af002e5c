"""The FastAPI application: create_app(settings) with a lifespan that loads, verifies and warms up
the model bundle before the service reports ready. Routes only parse, submit and shape responses.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import logging
import time
from collections.abc import AsyncIterator
from typing import Any

import cv2
import numpy as np
from fastapi import FastAPI, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST
from pydantic import BaseModel, ValidationError
from starlette.datastructures import UploadFile

from service import http_errors, kserve
from service.admission import MemoryBudget
from service.batcher import BatchResult, DynamicBatcher
from service.bundle import load_bundle
from service.dispatch import ClientGone, request_timeout_s, submit
from service.engines import open_engine
from service.errors import (
    Forbidden,
    ImageTooLarge,
    TooManyPairs,
    Unauthorized,
    UnsupportedMediaType,
)
from service.gallery import open_gallery
from service.json_lift import lift_long_strings
from service.metrics import Metrics
from service.middleware import RequestGuard
from service.offload import read_body, run_sized
from service.pipeline import Preprocessor, RawPair, b64_image, l2_normalise, postprocess
from service.preprocess import ImageLimits
from service.schemas import (
    TACTILE_B,
    EmbedRequest,
    EmbedResponse,
    Health,
    PredictRequest,
    PredictResponse,
    ReferencesAdd,
    ReferencesAdded,
    ReferencesList,
)
from service.settings import Settings, cores_available
from service.state import AppState, Loaded

logger = logging.getLogger(__name__)

# -- lifespan ---------------------------------------------------------------------------------------
def _load(settings: Settings, metrics: Metrics) -> tuple[Loaded, dict[int, float]]:
    bundle = load_bundle(settings.model_dir)
    engine, choice = open_engine(settings, bundle)
    warm = engine.warm_up(list(range(1, settings.max_batch_size + 1))) if settings.warmup else {}
    gallery = open_gallery(settings, bundle)
    limits = ImageLimits(settings.max_image_bytes, settings.max_image_pixels)
    batcher = DynamicBatcher(engine.infer, max_batch_size=settings.max_batch_size,
                             max_delay_ms=settings.max_delay_ms, max_queue_pairs=settings.max_queue_pairs,
                             workers=settings.engine_workers, engine_timeout_s=settings.engine_timeout_s,
                             on_batch=metrics.observe_batch)
    decode_threads = settings.decode_threads or cores_available()
    return Loaded(bundle, engine, choice, batcher, gallery, Preprocessor(bundle, limits, decode_threads)), warm


@contextlib.asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    state: AppState = app.state.vitapes
    cv2.setNumThreads(1)  # decoding runs in its own small pool; cv2's threads would oversubscribe
    loaded, warm = await asyncio.to_thread(_load, state.settings, state.metrics)
    await loaded.batcher.start()
    state.loaded, state.warmup_ms, state.ready = loaded, warm, True
    logger.info("ready: %s %s, warm-up %s ms", loaded.bundle.name, loaded.bundle.manifest.version,
                {k: round(v, 1) for k, v in warm.items()})
    try:
        yield
    finally:
        state.ready = False
        await loaded.batcher.stop(state.settings.drain_s)
        loaded.preprocessor.close()
        await asyncio.to_thread(loaded.gallery.close)


# -- request parsing --------------------------------------------------------------------------------
def content_type(request: Request) -> str:
    return request.headers.get("content-type", "").split(";")[0].strip().lower()


def _body_errors(exc: ValidationError) -> RequestValidationError:
    return RequestValidationError([{**e, "loc": ("body", *e["loc"])} for e in exc.errors()])


def validate_json(model: type[BaseModel], body: bytes | bytearray) -> Any:
    try:
        return model.model_validate_json(body)
    except ValidationError as exc:
        raise _body_errors(exc) from None


async def _form_file(form: Any, name: str, limit: int) -> bytes:
    item = form.get(name)
    if not isinstance(item, UploadFile):
        raise RequestValidationError([{"loc": ("body", name), "msg": "Field required (a file part)",
                                       "type": "missing"}])
    data = await item.read(limit + 1)
    if len(data) > limit:
        raise ImageTooLarge(f"pairs[0].{name}: image is over the limit of {limit} bytes")
    return data


Image = str | memoryview


def _json_images(body: bytes | bytearray, model: type[BaseModel], items: str
                 ) -> tuple[Any, list[tuple[Image, Image, Image | None]]]:
    """Validate a JSON body whose list `items` holds base64 `visual`/`tactile`[/`tactile_b`] strings
    -> the request and each item's (visual, tactile, tactile_b or None). Long strings are not copied
    (json_lift)."""
    lifted = lift_long_strings(body)
    if lifted is not None:
        req = validate_json(model, lifted.skeleton)
        taken = [(lifted.take(it.visual), lifted.take(it.tactile),
                  None if it.tactile_b is None else lifted.take(it.tactile_b)) for it in getattr(req, items)]
        images = [(v, t, b) for (v, t, b), it in zip(taken, getattr(req, items), strict=True)
                  if v is not None and t is not None and (b is not None) == (it.tactile_b is not None)]
        if not lifted.strings and len(images) == len(taken):
            return req, images
    req = validate_json(model, body)  # a long string outside the image fields: the schema sees all
    return req, [(it.visual, it.tactile, it.tactile_b) for it in getattr(req, items)]


def _raw_pairs(images: list[tuple[Image, Image, Image | None]], item: str, limit: int) -> list[RawPair]:
    return [RawPair(b64_image(v, f"{item}[{i}].visual", limit), b64_image(t, f"{item}[{i}].tactile", limit),
                    None if b is None else b64_image(b, f"{item}[{i}].tactile_b", limit))
            for i, (v, t, b) in enumerate(images)]


def _json_pairs(body: bytearray, model: type[BaseModel], settings: Settings) -> tuple[list[RawPair], Any]:
    """Validate, then base64-decode (runs in the parsing thread for large bodies)."""
    req, images = _json_images(body, model, "pairs")
    if len(images) > settings.max_pairs_per_request:
        raise TooManyPairs(f"{len(images)} pairs in one request; the limit is "
                           f"{settings.max_pairs_per_request}")
    return _raw_pairs(images, "pairs", settings.max_image_bytes), req


async def read_pairs(request: Request, settings: Settings, model: type[BaseModel]
                     ) -> tuple[list[RawPair], Any]:
    """JSON with base64 images, or multipart with files `visual`, `tactile` [and `tactile_b`] (one pair)."""
    ctype = content_type(request)
    limit = settings.max_image_bytes
    if ctype == "application/json":
        body = await read_body(request)
        return await run_sized(len(body), _json_pairs, body, model, settings)
    if ctype == "multipart/form-data":
        async with request.form(max_files=3, max_fields=8) as form:
            second = await _form_file(form, "tactile_b", limit) if "tactile_b" in form else None
            pair = RawPair(await _form_file(form, "visual", limit), await _form_file(form, "tactile", limit), second)
            fields = {k: v for k, v in form.items() if isinstance(v, str)}
        options: dict[str, Any] = {k: fields[k] for k in ("top_k", "matches", "include_embedding") if k in fields}
        placeholder: dict[str, Any] = {"pairs": [{"visual": "", "tactile": ""}]}
        if model is PredictRequest:
            placeholder.update(options)
        try:
            req = model.model_validate(placeholder)
        except ValidationError as exc:
            raise _body_errors(exc) from None
        return [pair], req
    raise UnsupportedMediaType(f"content type {ctype or '(none)'!r} is not supported; send "
                               "application/json or multipart/form-data")


async def compute(request: Request, loaded: Loaded, pairs: list[RawPair], deadline: float) -> BatchResult:
    """Admit (or refuse with 503 before any decoding), decode off the loop, batch, infer.

    `deadline` is time.monotonic() based and counts from the request's arrival."""
    reservation = loaded.batcher.reserve(len(pairs))
    try:
        tensors = await loaded.preprocessor.tensors(pairs)
        return await submit(request, loaded.batcher, tensors, deadline - time.monotonic(), reservation)
    finally:
        reservation.release()


def _reference_pairs(body: bytearray, settings: Settings) -> tuple[list[RawPair], ReferencesAdd]:
    req, images = _json_images(body, ReferencesAdd, "items")
    return _raw_pairs(images, "items", settings.max_image_bytes), req


def timing(result: BatchResult, started: float) -> dict[str, Any]:
    return {"queue_ms": round(result.queue_ms, 3), "inference_ms": round(result.inference_ms, 3),
            "total_ms": round((time.monotonic() - started) * 1000, 3), "batch_size": result.batch_size}


def check_key(request: Request, settings: Settings) -> None:
    if settings.api_key is None:
        return
    header = request.headers.get("authorization", "")
    scheme, _, token = header.partition(" ")
    if scheme.lower() != "bearer" or not token:
        raise Unauthorized("this endpoint needs 'Authorization: Bearer <VITAPES_API_KEY>'")
    if not hmac.compare_digest(token.encode(), settings.api_key.get_secret_value().encode()):
        raise Forbidden("the API key is wrong")


# -- the application --------------------------------------------------------------------------------
def _body_schema(*models: type[BaseModel], multipart: bool) -> dict[str, Any]:
    content: dict[str, Any] = {"application/json": {"schema": {"$ref": f"#/components/schemas/{models[0].__name__}"}}}
    if multipart:
        props: dict[str, Any] = {"visual": {"type": "string", "format": "binary"},
                                 "tactile": {"type": "string", "format": "binary"},
                                 "tactile_b": {"type": "string", "format": "binary", "description": TACTILE_B}}
        if models[0] is PredictRequest:
            props.update({"top_k": {"type": "integer", "default": 3}, "matches": {"type": "integer", "default": 5},
                          "include_embedding": {"type": "boolean", "default": False}})
        content["multipart/form-data"] = {"schema": {"type": "object", "required": ["visual", "tactile"],
                                                     "properties": props}}
    return {"requestBody": {"required": True, "content": content}}


def create_app(settings: Settings) -> FastAPI:
    # No ORJSONResponse: with a response model FastAPI serialises straight to JSON bytes in pydantic-core
    # (Rust), which FastAPI documents as faster, and it deprecates ORJSONResponse.
    app = FastAPI(title="ViTaPEs visuotactile inference", version="1.0.0", lifespan=lifespan,
                  description="Embeddings, class predictions and zero-shot matches for visual + "
                              "tactile image pairs, with dynamic batching and measured throughput.")
    state = AppState(settings, Metrics(settings.max_batch_size))
    app.state.vitapes = state
    http_errors.install(app)
    app.add_exception_handler(ClientGone, _client_gone_handler)
    state.budget = MemoryBudget(settings.inflight_budget())
    app.add_middleware(RequestGuard, state=state)
    _inference_routes(app, state)
    _reference_routes(app, state)
    _ops_routes(app, state)
    app.include_router(kserve.router(state))
    _attach_openapi(app)
    return app




def _inference_routes(app: FastAPI, state: AppState) -> None:
    settings, err = state.settings, http_errors.ERROR_RESPONSES

    async def run_model(request: Request, model: type[BaseModel]
                        ) -> tuple[Loaded, Any, BatchResult, float, int]:
        started = time.monotonic()
        loaded = state.require()
        loaded.batcher.refuse_if_full()
        pairs, req = await read_pairs(request, settings, model)
        result = await compute(request, loaded, pairs, started + request_timeout_s(request, settings))
        return loaded, req, result, started, len(pairs)

    @app.post("/predict", response_model=PredictResponse, responses=err, tags=["inference"],
              openapi_extra=_body_schema(PredictRequest, multipart=True))
    async def predict(request: Request) -> Any:
        """Class predictions per head, nearest references, and optionally the embedding."""
        loaded, req, result, started, n = await run_model(request, PredictRequest)
        results = postprocess(loaded.bundle, loaded.gallery, result.outputs, req.top_k, req.matches,
                              req.include_embedding)
        t = timing(result, started)
        state.metrics.observe_served("/predict", n, t["total_ms"])
        return {"model": _model_ref(loaded), "results": results, "timing": t}

    @app.post("/embed", response_model=EmbedResponse, responses=err, tags=["inference"],
              openapi_extra=_body_schema(EmbedRequest, multipart=True))
    async def embed(request: Request) -> Any:
        """L2-normalised embeddings of the pairs."""
        loaded, _, result, started, n = await run_model(request, EmbedRequest)
        emb = result.outputs[loaded.bundle.manifest.outputs.embedding.onnx_name]
        emb = l2_normalise(emb)
        t = timing(result, started)
        state.metrics.observe_served("/embed", n, t["total_ms"])
        return {"model": _model_ref(loaded), "dim": int(emb.shape[1]), "embeddings": emb.tolist(), "timing": t}


def _reference_routes(app: FastAPI, state: AppState) -> None:
    settings, err = state.settings, http_errors.ERROR_RESPONSES

    @app.get("/references", response_model=ReferencesList, tags=["references"])
    async def list_references() -> Any:
        """The zero-shot gallery: bundled references and those registered at run time."""
        loaded = state.require()
        items = loaded.gallery.items()
        return {"model": _model_ref(loaded), "count": len(items), "items": items}

    @app.post("/references", response_model=ReferencesAdded, status_code=201, responses=err,
              tags=["references"], openapi_extra=_body_schema(ReferencesAdd, multipart=False))
    async def add_references(request: Request) -> Any:
        """Register labelled pairs, all or none (persisted in the gallery store); needs the API key if set."""
        check_key(request, settings)
        loaded = state.require()
        if content_type(request) != "application/json":
            raise UnsupportedMediaType("POST /references takes application/json")
        body = await read_body(request)
        pairs, req = await run_sized(len(body), _reference_pairs, body, settings)
        loaded.gallery.require_writable()
        deadline = time.monotonic() + request_timeout_s(request, settings)
        embeddings = []
        step = settings.max_batch_size
        for start in range(0, len(pairs), step):
            result = await compute(request, loaded, pairs[start:start + step], deadline)
            embeddings.append(result.outputs[loaded.bundle.manifest.outputs.embedding.onnx_name])
        emb = np.concatenate(embeddings)
        emb = l2_normalise(emb)
        await asyncio.to_thread(loaded.gallery.add, [it.id for it in req.items],
                                [it.label for it in req.items], emb)
        return {"added": [it.id for it in req.items], "count": len(loaded.gallery)}

    @app.delete("/references/{ref_id:path}", status_code=204, responses=err, tags=["references"])
    async def delete_reference(ref_id: str, request: Request) -> Response:
        """Remove a run-time reference; needs the API key if set."""
        check_key(request, settings)
        loaded = state.require()
        await asyncio.to_thread(loaded.gallery.delete, ref_id)
        return Response(status_code=204)


def _ops_routes(app: FastAPI, state: AppState) -> None:
    settings, err = state.settings, http_errors.ERROR_RESPONSES

    @app.get("/health/live", response_model=Health, tags=["health"])
    async def live() -> Any:
        """The process is up (it may still be loading)."""
        return {"status": "live"}

    @app.get("/health/ready", response_model=Health, responses={503: err[503]}, tags=["health"])
    async def ready() -> Any:
        """200 once the model is loaded and warmed up; 503 before that, while draining, and while an
        engine call that passed the watchdog has not returned. The detail says whether the gallery
        store is ok or degraded (predictions go on with known references)."""
        loaded = state.require_ready()
        return {"status": "ready", "detail": {"gallery": loaded.gallery.status()}}

    @app.get("/stats", tags=["observability"])
    async def stats() -> dict[str, Any]:
        """Measured throughput (pairs/s, requests/s over 10 s, 60 s, since start), batch sizes,
        latency percentiles (queue, inference, end to end) and engine info."""
        loaded = state.loaded
        engine = loaded.engine_info() if loaded else {}
        if loaded:
            engine.update({"max_batch_size": settings.max_batch_size, "max_delay_ms": settings.max_delay_ms,
                           "max_queue_pairs": settings.max_queue_pairs,
                           "request_timeout_ms": settings.request_timeout_ms,
                           "workers": settings.engine_workers, "warmup_ms": state.warmup_ms,
                           "cancelled_requests": loaded.batcher.cancelled,
                           "expired_requests": loaded.batcher.expired,
                           "watchdog_timeouts": loaded.batcher.watchdog_timeouts,
                           "abandoned_calls": loaded.batcher.abandoned_calls})
        budget = state.budget
        admission = {"budget_bytes": budget.total, "in_flight_bytes": budget.used,
                     "refused_requests": budget.refused} if budget else {}
        q = loaded.batcher if loaded else None
        snap = state.metrics.snapshot(q.queued_pairs if q else 0, q.queued_requests if q else 0, engine)
        gallery = loaded.gallery.status() if loaded else None
        return {"ready": state.ready and not state.draining, "admission": admission, **snap, "gallery": gallery}

    @app.get("/metrics", tags=["observability"], response_class=Response,
             responses={200: {"content": {CONTENT_TYPE_LATEST.split(";")[0]: {}}}})
    async def metrics() -> Response:
        """Prometheus text exposition."""
        q = state.loaded.batcher.queued_pairs if state.loaded else 0
        return Response(state.metrics.prometheus(q), media_type=CONTENT_TYPE_LATEST)

    @app.get("/model", tags=["model"], responses={503: err[503]})
    async def model_info() -> dict[str, Any]:
        """The bundle manifest's public part, plus the engine and batching in use."""
        loaded = state.require()
        return {**loaded.bundle.public_info(), "engine": loaded.engine_info(),
                "references": len(loaded.gallery)}


def _model_ref(loaded: Loaded) -> dict[str, str]:
    return {"name": loaded.bundle.name, "version": loaded.bundle.manifest.version}


def _attach_openapi(app: FastAPI) -> None:
    """Request bodies parsed by hand (JSON or multipart) still get their schemas in components."""
    extra = (PredictRequest, EmbedRequest, ReferencesAdd, kserve.InferRequest)

    def openapi() -> dict[str, Any]:
        if app.openapi_schema:
            return app.openapi_schema
        spec = get_openapi(title=app.title, version=app.version, description=app.description,
                           routes=app.routes)
        schemas = spec.setdefault("components", {}).setdefault("schemas", {})
        for model in extra:
            full = model.model_json_schema(ref_template="#/components/schemas/{model}")
            for name, sub in full.pop("$defs", {}).items():
                schemas.setdefault(name, sub)
            schemas[model.__name__] = full
        app.openapi_schema = spec
        return spec

    app.openapi = openapi  # type: ignore[method-assign]


async def _client_gone_handler(_: Request, __: Exception) -> Response:
    return JSONResponse({"error": {"code": "client_closed", "message": "client disconnected"}}, status_code=499)


