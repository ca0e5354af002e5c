"""The FastAPI application: create_app(settings) with a lifespan that loads, verifies and warms up
the model bundle before the service reports ready. Routes only parse, submit and shape responses.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import logging
from collections.abc import AsyncIterator
from typing import Annotated, Any

import cv2
import numpy as np
from fastapi import FastAPI, Path, Request, Response
from fastapi.openapi.utils import get_openapi
from prometheus_client import CONTENT_TYPE_LATEST
from pydantic import BaseModel

from service import web
from service.api import http_errors, kserve
from service.api.middleware import RequestGuard
from service.api.parsing import IMAGE_FIELDS, content_type, form_options, read_json_pairs, read_pairs
from service.api.schemas import (
    REFERENCE_ID_PATTERN,
    TACTILE_B,
    EmbedRequest,
    EmbedResponse,
    Health,
    ImagePair,
    PredictRequest,
    PredictResponse,
    ReferencesAdd,
    ReferencesAdded,
    ReferencesList,
)
from service.engines import open_engine
from service.errors import Forbidden, NoSensorFrame, Unauthorized, UnsupportedMediaType
from service.gallery import open_gallery
from service.serving.admission import MemoryBudget
from service.serving.batcher import DynamicBatcher
from service.serving.metrics import Metrics
from service.serving.pipeline import Preprocessor, RawPair, postprocess
from service.serving.request_path import Computed, RequestPath, Work
from service.serving.state import AppState, Loaded
from service.settings import Settings, cores_available
from vitapes_bundle.bundle import load_bundle, read_manifest
from vitapes_bundle.outputs import l2_normalise
from vitapes_bundle.preprocess import ImageLimits
from vitapes_bundle.sensors import SENSOR_NAME_PATTERN, encode_frame, frame_files, with_frames_from

logger = logging.getLogger(__name__)

# -- lifespan ---------------------------------------------------------------------------------------
def _load(settings: Settings, metrics: Metrics) -> tuple[Loaded, dict[int, float]]:
    bundle = with_frames_from(load_bundle(settings.model_dir), settings.sensor_frames)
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


# -- request handling -------------------------------------------------------------------------------
def image_work(loaded: Loaded, pairs: list[RawPair]) -> Work:
    async def decode(start: int, stop: int) -> dict[str, np.ndarray]:
        return await loaded.preprocessor.tensors(pairs[start:stop])

    return Work(len(pairs), decode)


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
def _body_schema(model: type[BaseModel], multipart: bool) -> dict[str, Any]:
    """The request body of a route parsed by hand: JSON per the model; multipart with one pair's
    files and the model's options as text fields, with the JSON schema's own types and limits."""
    content: dict[str, Any] = {"application/json": {"schema": {"$ref": f"#/components/schemas/{model.__name__}"}}}
    if multipart:
        file = {"type": "string", "format": "binary", "description": "an encoded JPEG/PNG/WebP/BMP image file"}
        props: dict[str, Any] = dict.fromkeys(IMAGE_FIELDS, file)
        props["tactile_b"] = {**file, "description": TACTILE_B}
        props["sensor"] = ImagePair.model_json_schema()["properties"]["sensor"]
        options = model.model_json_schema()["properties"]
        props.update({k: options[k] for k in form_options(model)})
        content["multipart/form-data"] = {"schema": {"type": "object", "required": list(IMAGE_FIELDS),
                                                     "properties": props, "additionalProperties": False}}
    return {"requestBody": {"required": True, "content": content}}


def create_app(settings: Settings) -> FastAPI:
    # No ORJSONResponse: with a response model FastAPI serialises straight to JSON bytes in pydantic-core
    # (Rust), which FastAPI documents as faster, and it deprecates ORJSONResponse.
    app = FastAPI(title="ViTaPEs visuotactile inference", version="1.0.0", lifespan=lifespan,
                  docs_url=None, redoc_url=None,  # served offline by service.web
                  description="Embeddings, class predictions and zero-shot matches for visual + "
                              "tactile image pairs, with dynamic batching and measured throughput.")
    state = AppState(settings, Metrics(settings.max_batch_size))
    app.state.vitapes = state
    http_errors.install(app)
    state.budget = MemoryBudget(settings.inflight_budget())
    app.add_middleware(RequestGuard, state=state)
    path = RequestPath(state)
    _inference_routes(app, state, path)
    _reference_routes(app, state, path)
    _ops_routes(app, state)
    app.include_router(kserve.router(state, path))
    web.install(app, settings.examples_dir)
    _attach_openapi(app, settings)
    return app


def _inference_routes(app: FastAPI, state: AppState, path: RequestPath) -> None:
    settings, err = state.settings, http_errors.ERROR_RESPONSES

    async def run_model(request: Request, model: type[BaseModel]) -> tuple[Loaded, Any, Computed]:
        loaded, started = path.admit()
        pairs, req = await read_pairs(request, settings, model)
        return loaded, req, await path.compute(request, loaded, image_work(loaded, pairs), started)

    @app.post("/predict", response_model=PredictResponse, responses=err, tags=["inference"],
              openapi_extra=_body_schema(PredictRequest, multipart=True))
    async def predict(request: Request) -> Any:
        """Class predictions per head, nearest references, and optionally the embedding."""
        loaded, req, done = await run_model(request, PredictRequest)
        # Off the event loop: the gallery search is a matrix product linear in its size, or a query
        # to the database's index.
        results = await asyncio.to_thread(postprocess, loaded.bundle, loaded.gallery, done.outputs, req.top_k,
                                          req.matches, req.include_embedding)
        return {"model": _model_ref(loaded), "results": results, "timing": path.served("/predict", done)}

    @app.post("/embed", response_model=EmbedResponse, responses=err, tags=["inference"],
              openapi_extra=_body_schema(EmbedRequest, multipart=True))
    async def embed(request: Request) -> Any:
        """L2-normalised embeddings of the pairs."""
        loaded, _, done = await run_model(request, EmbedRequest)
        emb = l2_normalise(done.outputs[loaded.bundle.manifest.outputs.embedding.onnx_name])
        return {"model": _model_ref(loaded), "dim": int(emb.shape[1]), "embeddings": emb.tolist(),
                "timing": path.served("/embed", done)}


def _reference_routes(app: FastAPI, state: AppState, path: RequestPath) -> None:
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
        loaded, started = path.admit()
        if content_type(request) != "application/json":
            raise UnsupportedMediaType("POST /references takes application/json")
        pairs, req = await read_json_pairs(request, settings, ReferencesAdd, items="items")
        loaded.gallery.require_writable()
        done = await path.compute(request, loaded, image_work(loaded, pairs), started, chunk=settings.max_batch_size)
        emb = l2_normalise(done.outputs[loaded.bundle.manifest.outputs.embedding.onnx_name])
        await asyncio.to_thread(loaded.gallery.add, [it.id for it in req.items],
                                [it.label for it in req.items], emb)
        path.served("/references", done)
        return {"added": [it.id for it in req.items], "count": len(loaded.gallery)}

    @app.delete("/references/{ref_id:path}", status_code=204, responses=err, tags=["references"])
    async def delete_reference(request: Request, ref_id: Annotated[str, Path(pattern=REFERENCE_ID_PATTERN,
                                                                             max_length=200)]) -> Response:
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
                "references": len(loaded.gallery), "sensors": list(loaded.bundle.sensors)}

    @app.get("/model/sensors/{name}", tags=["model"], response_class=Response,
             responses={200: {"content": {"image/png": {}}, "description": "the no-contact frame"},
                        404: err[404], 422: err[422], 503: err[503]})
    async def sensor_frame(name: Annotated[str, Path(pattern=SENSOR_NAME_PATTERN)]) -> Response:
        """A sensor's no-contact frame as the model subtracts it: PNG at the tactile input size (for
        clients that preprocess themselves, such as KServe v2's)."""
        bundle = state.require().bundle
        if name not in bundle.sensor_frames:
            known = ", ".join(bundle.sensors) or "none: this model takes tactile frames as they are"
            raise NoSensorFrame(f"no no-contact frame for sensor {name!r}; the model holds {known}")
        return Response(encode_frame(bundle.sensor_frames[name]), media_type="image/png")


def _model_ref(loaded: Loaded) -> dict[str, str]:
    return {"name": loaded.bundle.name, "version": loaded.bundle.manifest.version}


def _json_pair_bodies(spec: dict[str, Any]) -> list[dict[str, Any]]:
    """JSON's schemas of one pair: ImagePair and ReferenceIn."""
    schemas = spec["components"]["schemas"]
    return [schemas["ImagePair"], schemas["ReferenceIn"]]


def _form_bodies(spec: dict[str, Any]) -> list[dict[str, Any]]:
    """Each multipart form's schema (one pair as files and text fields)."""
    forms = []
    for item in spec["paths"].values():
        for operation in item.values():
            form = operation.get("requestBody", {}).get("content", {}).get("multipart/form-data")
            if form is not None:
                forms.append(form["schema"])
    return forms


def _sensor_field(spec: dict[str, Any], sensors: list[str]) -> None:
    """`sensor` exists only for a bundle fed difference frames (preprocess.tactile_reference), and
    takes the names of the sensors it serves: JSON's may also be null, a form's is a plain string."""
    named = {"type": "string", "enum": sensors}
    for body in _json_pair_bodies(spec):
        prop = body["properties"].pop("sensor")
        if sensors:
            body["properties"]["sensor"] = {**prop, "anyOf": [named, {"type": "null"}]}
    for body in _form_bodies(spec):
        prop = body["properties"].pop("sensor")
        if sensors:
            body["properties"]["sensor"] = {**named, "description": prop["description"]}
    frame = spec["paths"].get("/model/sensors/{name}", {}).get("get")
    if frame is not None and sensors:
        frame["parameters"][0]["schema"]["enum"] = sensors


def served_sensors(settings: Settings) -> list[str]:
    """The sensor names a request may send: the bundle's frames and VITAPES_SENSOR_FRAMES' files
    (read from the manifest and the folder's file names: the schema is served before any model loads)."""
    reference = read_manifest(settings.model_dir).preprocess.tactile_reference
    if reference is None:
        return []
    folder = settings.sensor_frames
    extra = {f.stem for f in frame_files(folder)} if folder is not None else set()
    return sorted(set(reference.frames) | extra)


def _second_tactile_frame(spec: dict[str, Any], required: bool) -> None:
    """`tactile_b` is required by a bundle with 6 tactile channels and refused by any other: the
    served schema says which, for the bundle it serves (the field's description says why)."""
    for body in _json_pair_bodies(spec) + _form_bodies(spec):
        if required:
            prop = body["properties"]["tactile_b"]
            if "anyOf" in prop:  # the model's `str | None`: here a string it must be
                body["properties"]["tactile_b"] = {**prop["anyOf"][0], "description": prop.get("description", "")}
            body["required"] = [*body.get("required", []), "tactile_b"]
        else:
            body["properties"].pop("tactile_b", None)


def _attach_openapi(app: FastAPI, settings: Settings) -> None:
    """Request bodies parsed by hand (JSON or multipart) still get their schemas in components, with
    the limits of the settings in effect (`maxItems` of pairs)."""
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
        for model in (PredictRequest, EmbedRequest):
            schemas[model.__name__]["properties"]["pairs"]["maxItems"] = settings.max_pairs_per_request
        manifest = read_manifest(settings.model_dir)
        _second_tactile_frame(spec, manifest.architecture.tactile_channels == 6)
        _sensor_field(spec, served_sensors(settings))
        app.openapi_schema = spec
        return spec

    app.openapi = openapi  # type: ignore[method-assign]
