"""What the running service holds once the lifespan has loaded the model."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from service.engines import Choice, Engine
from service.errors import NotReady
from service.gallery import Gallery
from service.serving.admission import MemoryBudget
from service.serving.batcher import DynamicBatcher
from service.serving.metrics import Metrics
from service.serving.pipeline import Preprocessor
from service.serving.tracing import Tracing
from service.settings import Settings
from vitapes_bundle.bundle import Bundle


@dataclass
class Loaded:
    bundle: Bundle
    engine: Engine
    choice: Choice
    batcher: DynamicBatcher
    gallery: Gallery
    preprocessor: Preprocessor

    def model_ref(self) -> dict[str, str]:
        """The model that computed an answer, as every answer names it."""
        return {"name": self.bundle.name, "version": self.bundle.manifest.version}

    def engine_info(self) -> dict[str, Any]:
        """The engine in use and why it was chosen (for /model and /stats)."""
        check = self.bundle.check(self.choice.runtime, self.choice.precision)
        gate = (
            None
            if check is None
            else {
                **check.model_dump(include={"top1_agreement", "min_cosine", "accuracy", "fp32_accuracy", "pairs"}),
                "failures": check.failures(),
            }
        )
        return {
            **self.engine.info(),
            "verified": self.choice.verified,
            "reason": self.choice.reason,
            "measured": [asdict(m) for m in self.choice.measurements],
            "accuracy_gate": gate,
        }


@dataclass
class AppState:
    settings: Settings
    metrics: Metrics
    loaded: Loaded | None = None
    ready: bool = False
    draining: bool = False
    warmup_ms: dict[int, float] = field(default_factory=dict)
    budget: MemoryBudget | None = None  # set by create_app; read by /stats
    requests_in_flight: int = 0  # HTTP requests inside the app (RequestGuard counts them)
    tracing: Tracing = field(default_factory=Tracing)  # off unless an OTLP endpoint is set

    def require(self) -> Loaded:
        """The loaded model, or NotReady (503) while starting or draining."""
        if self.draining:
            raise NotReady("the service is draining for shutdown; retry on another replica")
        if not self.ready or self.loaded is None:
            raise NotReady("the model is still loading; retry shortly")
        return self.loaded

    def require_ready(self) -> Loaded:
        """require(), and not while an engine call the watchdog gave up on is still running: an
        engine that hangs keeps this replica out of rotation until it returns."""
        loaded = self.require()
        if loaded.batcher.abandoned_calls:
            raise NotReady(
                f"{loaded.batcher.abandoned_calls} engine call(s) passed the watchdog and have not returned yet"
            )
        return loaded
