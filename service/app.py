"""The FastAPI application: create_app(settings) with a lifespan that loads, verifies and warms up
the model bundle before the service reports ready. Routes only parse, submit and shape responses.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator

import cv2
from fastapi import FastAPI

from service import web
from service.api import http_errors, inference, kserve, ops, references, stream
from service.api.auth import SHORT_KEY, short_keys, write_mode
from service.api.middleware import RequestGuard
from service.api.openapi import attach_openapi
from service.engines import open_engine
from service.gallery import open_gallery
from service.serving.admission import MemoryBudget
from service.serving.batcher import DynamicBatcher
from service.serving.metrics import Metrics
from service.serving.pipeline import Preprocessor
from service.serving.request_path import RequestPath
from service.serving.state import AppState, Loaded
from service.serving.tracing import Tracing
from service.settings import Settings, cores_available
from vitapes_bundle.bundle import load_bundle
from vitapes_bundle.sensors import with_frames_from

logger = logging.getLogger(__name__)
GRPC_GRACE_S = 1.0  # for gRPC answers still being written at shutdown


# -- lifespan ---------------------------------------------------------------------------------------
def _load(settings: Settings, metrics: Metrics) -> tuple[Loaded, dict[int, float]]:
    bundle = with_frames_from(load_bundle(settings.model_dir), settings.sensor_frames)
    engine, choice = open_engine(settings, bundle)
    warm = engine.warm_up(list(range(1, settings.max_batch_size + 1))) if settings.warmup else {}
    gallery = open_gallery(settings, bundle)
    batcher = DynamicBatcher(
        engine.infer,
        max_batch_size=settings.max_batch_size,
        max_delay_ms=settings.max_delay_ms,
        max_queue_pairs=settings.max_queue_pairs,
        workers=choice.workers,  # the probe may have chosen OpenVINO streams
        engine_timeout_s=settings.engine_timeout_s,
        max_realtime_pairs=settings.max_realtime_pairs or None,
        bulk_pairs_under_realtime=settings.bulk_pairs_under_realtime,
        on_batch=metrics.observe_batch,
    )
    decode_threads = settings.decode_threads or cores_available()
    preprocessor = Preprocessor(bundle, settings.image_limits(), decode_threads)
    return Loaded(bundle, engine, choice, batcher, gallery, preprocessor), warm


@contextlib.asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    state: AppState = app.state.vitapes
    cv2.setNumThreads(1)  # decoding runs in its own small pool; cv2's threads would oversubscribe
    loaded, warm = await asyncio.to_thread(_load, state.settings, state.metrics)
    await loaded.batcher.start()
    state.loaded, state.warmup_ms, state.ready = loaded, warm, True
    logger.info("%s", write_mode(state.settings))
    if short := short_keys(state.settings):
        logger.warning("%d API key(s) shorter than %d characters: a short key is guessable", short, SHORT_KEY)
    logger.info(
        "ready: %s %s, warm-up %s ms",
        loaded.bundle.name,
        loaded.bundle.manifest.version,
        {k: round(v, 1) for k, v in warm.items()},
    )
    grpc_server = None
    if state.settings.grpc_port:  # imported only then: its messages are generated at setup
        from service.api import grpc_v2

        grpc_server = await grpc_v2.start_server(state, app.state.request_path)
    try:
        yield
    finally:
        state.ready = False
        if grpc_server is not None:
            await grpc_server.stop(GRPC_GRACE_S)  # calls in flight were drained with the HTTP requests
        await loaded.batcher.stop(state.settings.drain_s)
        loaded.preprocessor.close()
        await asyncio.to_thread(loaded.gallery.close)
        await asyncio.to_thread(state.tracing.shutdown)  # the last spans go out before the process ends


# -- the application --------------------------------------------------------------------------------
def create_app(settings: Settings) -> FastAPI:
    # No ORJSONResponse: with a response model FastAPI serialises straight to JSON bytes in pydantic-core
    # (Rust), which FastAPI documents as faster, and it deprecates ORJSONResponse.
    app = FastAPI(
        title="ViTaPEs visuotactile inference",
        version="1.0.0",
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,  # served offline by service.web
        description="Embeddings, class predictions and zero-shot matches for visual + "
        "tactile image pairs, with dynamic batching and measured throughput.",
    )
    state = AppState(settings, Metrics(settings.max_batch_size), tracing=Tracing.from_environment())
    app.state.vitapes = state
    http_errors.install(app)
    state.budget = MemoryBudget(settings.inflight_budget())
    app.add_middleware(RequestGuard, state=state)
    path = RequestPath(state)
    app.state.request_path = path  # the lifespan's gRPC server takes the same path
    app.include_router(inference.router(state, path))
    app.include_router(references.router(state, path))
    app.include_router(ops.router(state))
    app.include_router(kserve.router(state, path))
    app.include_router(stream.router(state, path))
    web.install(app, settings.examples_dir)
    attach_openapi(app, settings)
    if state.tracing.enabled:
        _instrument(app, state.tracing)
    return app


def _instrument(app: FastAPI, tracing: Tracing) -> None:
    """A server span per request, continuing the caller's W3C traceparent; the probes and /metrics,
    which schedulers poll, make none."""
    from opentelemetry.instrumentation.fastapi import FastAPIInstrumentor

    FastAPIInstrumentor.instrument_app(
        app, tracer_provider=tracing.provider, excluded_urls="health/live,health/ready,v2/health,metrics"
    )
    logger.info("tracing: spans go to the OTLP endpoint (OTEL_EXPORTER_OTLP_ENDPOINT)")
