"""What the running service holds once the lifespan has loaded the models: the settings, the
metrics, the served models, readiness and draining, and the requests in flight."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Protocol

from service.errors import DomainError, NotReady
from service.serving.loaded import Loaded
from service.serving.memory_budget import MemoryBudget
from service.serving.metrics import Metrics
from service.serving.tracing import Tracing
from service.settings import Settings


class Models(Protocol):
    """The served models (service/serving/registry.py), as the request path sees them."""

    default: str

    def get(self, name: str | None = None, version: str | None = None) -> Loaded: ...

    def loaded(self) -> list[Loaded]: ...


@dataclass
class AppState:
    settings: Settings
    metrics: Metrics
    models: Models | None = None  # set by the lifespan once the default model is loaded
    ready: bool = False
    draining: bool = False
    budget: MemoryBudget | None = None  # set by create_app; read by /stats
    requests_in_flight: int = 0  # requests inside the app, of every transport (in_flight() counts them)
    tracing: Tracing = field(default_factory=Tracing)  # off unless an OTLP endpoint is set

    @contextlib.contextmanager
    def in_flight(self) -> Iterator[None]:
        """Counts a request (HTTP, gRPC, a stream's frame) while it is inside the app: a drain
        (service/server.py) waits for the count to reach zero."""
        self.requests_in_flight += 1
        try:
            yield
        finally:
            self.requests_in_flight -= 1

    def require(self, name: str | None = None, version: str | None = None) -> Loaded:
        """The served version of model `name` (None: the default model), or NotReady (503) while
        starting or draining, UnknownModel (404) for a model or version not served."""
        if self.draining:
            raise NotReady("the service is draining for shutdown; retry on another replica")
        if not self.ready or self.models is None:
            raise NotReady("the model is still loading; retry shortly")
        return self.models.get(name, version)

    def require_started(self) -> None:
        """NotReady (503) until the models are loaded at start-up, and while draining."""
        if self.draining:
            raise NotReady("the service is draining for shutdown; retry on another replica")
        if not self.ready or self.models is None:
            raise NotReady("the models are still loading; retry shortly")

    @property
    def loaded(self) -> Loaded | None:
        """The default model's served version, if any."""
        if self.models is None:
            return None
        try:
            return self.models.get()
        except DomainError:
            return None

    def require_ready(self) -> None:
        """NotReady unless the models are loaded and no engine call the watchdog gave up on is still
        running: an engine that hangs keeps this replica out of rotation until it returns."""
        self.require_started()
        stuck = sum(m.batcher.abandoned_calls for m in self.models.loaded()) if self.models else 0
        if stuck:
            raise NotReady(f"{stuck} engine call(s) passed the watchdog and have not returned yet")
