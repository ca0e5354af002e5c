"""What operators and clients read about the running service: health, /stats, /metrics, /model
and a sensor's no-contact frame."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Path, Response
from prometheus_client import CONTENT_TYPE_LATEST

from service.api import auth, http_errors
from service.api.schemas import MODEL_QUERY, VERSION_QUERY, Health
from service.errors import NoSensorFrame
from service.serving.app_state import AppState
from service.serving.batcher import DynamicBatcher
from service.serving.loaded import Loaded
from vitapes_bundle.sensors import SENSOR_NAME_PATTERN, encode_frame


def _lanes(batcher: DynamicBatcher) -> dict[str, Any]:
    """The batcher's two lanes now, and what the realtime lane has done since start."""
    return {
        "lanes": batcher.lane_state(),
        "realtime_requests": batcher.realtime_served,
        "overtaken_pairs": batcher.overtaken_pairs,
        "bulk_pairs_under_realtime": batcher.bulk_pairs_under_realtime,
    }


def router(state: AppState) -> APIRouter:
    r = APIRouter()
    settings, err = state.settings, http_errors.ERROR_RESPONSES
    reads = auth.reads(settings)  # the probes stay open: kubelets send no key

    @r.get("/health/live", response_model=Health, tags=["health"])
    async def live() -> Any:
        """The process is up (it may still be loading)."""
        return {"status": "live"}

    @r.get("/health/ready", response_model=Health, responses={503: err[503]}, tags=["health"])
    async def ready() -> Any:
        """200 once the model is loaded and warmed up; 503 before that, while draining, and while an
        engine call that passed the watchdog has not returned. The detail says whether the gallery
        store is ok or degraded (predictions go on with known references)."""
        state.require_ready()
        loaded = state.loaded  # the default model's gallery (None if an operator unloaded it)
        return {"status": "ready", "detail": {"gallery": loaded.gallery.status() if loaded else None}}

    def model_stats(loaded: Loaded) -> dict[str, Any]:
        """One model's figures: throughput, batches, latencies, its engine, batcher and gallery."""
        b = loaded.batcher
        engine = {
            **loaded.engine_info(),
            "max_batch_size": settings.max_batch_size,
            "max_delay_ms": settings.max_delay_ms,
            "max_queue_pairs": settings.max_queue_pairs,
            "request_timeout_ms": settings.request_timeout_ms,
            "workers": loaded.choice.workers,
            "warmup_ms": loaded.warmup_ms,
            "cancelled_requests": b.cancelled,
            "expired_requests": b.expired,
            "watchdog_timeouts": b.watchdog_timeouts,
            "abandoned_calls": b.abandoned_calls,
        }
        snap = state.metrics.snapshot(loaded.bundle.name, b.queued_pairs, b.queued_requests, engine)
        return {
            "model": loaded.model_ref(),
            **snap,
            "cpu_ms": loaded.cpu.snapshot(),
            "batcher": _lanes(b),
            "gallery": loaded.gallery.status(),
        }

    @r.get("/stats", tags=["observability"], dependencies=reads)
    async def stats() -> dict[str, Any]:
        """Measured throughput (pairs/s, requests/s over 10 s, 60 s, since start), batch sizes,
        latency percentiles (queue, inference, end to end) and engine info: of the default model at
        the top level, of every model served under `models`."""
        budget = state.budget
        admission = (
            {"budget_bytes": budget.total, "in_flight_bytes": budget.used, "refused_requests": budget.refused}
            if budget
            else {}
        )
        served = state.models.loaded() if state.models else []
        default = state.loaded
        return {
            "ready": state.ready and not state.draining,
            "admission": admission,
            **(model_stats(default) if default else {}),
            "models": {m.bundle.name: model_stats(m) for m in served},
        }

    @r.get(
        "/metrics",
        tags=["observability"],
        dependencies=reads,
        response_class=Response,
        responses={200: {"content": {CONTENT_TYPE_LATEST.split(";")[0]: {}}}},
    )
    async def metrics() -> Response:
        """Prometheus text exposition; model requests, batches and queues labelled by `model`."""
        served = state.models.loaded() if state.models else []
        queued = {m.bundle.name: m.batcher.queued_pairs for m in served}
        return Response(state.metrics.prometheus(queued), media_type=CONTENT_TYPE_LATEST)

    @r.get("/model", tags=["model"], responses={404: err[404], 503: err[503]}, dependencies=reads)
    async def model_info(model: str | None = MODEL_QUERY, version: str | None = VERSION_QUERY) -> dict[str, Any]:
        """A model's manifest (its public part), plus the engine and batching in use: the default
        model's, or the one `?model=` names (GET /models lists them)."""
        loaded = state.require(model, version)
        return {
            **loaded.bundle.public_info(),
            "engine": loaded.engine_info(),
            "references": len(loaded.gallery),
            "sensors": list(loaded.bundle.sensors),
        }

    @r.get(
        "/model/sensors/{name}",
        tags=["model"],
        dependencies=reads,
        response_class=Response,
        responses={
            200: {"content": {"image/png": {}}, "description": "the no-contact frame"},
            404: err[404],
            422: err[422],
            503: err[503],
        },
    )
    async def sensor_frame(
        name: Annotated[str, Path(pattern=SENSOR_NAME_PATTERN)],
        model: str | None = MODEL_QUERY,
        version: str | None = VERSION_QUERY,
    ) -> Response:
        """A sensor's no-contact frame as the model subtracts it: PNG at the tactile input size (for
        clients that preprocess themselves, such as KServe v2's)."""
        bundle = state.require(model, version).bundle
        if name not in bundle.sensor_frames:
            known = ", ".join(bundle.sensors) or "none: this model takes tactile frames as they are"
            raise NoSensorFrame(f"no no-contact frame for sensor {name!r}; the model holds {known}")
        return Response(encode_frame(bundle.sensor_frames[name]), media_type="image/png")

    return r
