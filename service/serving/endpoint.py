"""The vocabulary of the request path: an `Endpoint` is one family of requests (/predict, /embed,
POST /references, KServe v2 infer) as four named steps over a typed request:

    parse(call) -> the request     read and validate the body; decode no pixel
    work(model, request) -> Work   how many pairs, and how rows of them become the model's inputs
    postprocess(model, request, outputs) -> outcome   softmax, a gallery search, a store's write
    answer(model, request, outcome, timing) -> the answer, still transport-neutral

service/serving/request_path.py runs them with the steps every endpoint shares (admit before the
body is read, decode after admission, batch within one deadline). A transport (service/api/:
HTTP routes, the gRPC servicer, the WebSocket) builds a `Call` and encodes the answer; that is all
it does.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import numpy as np

from service.serving.caller import Caller
from service.serving.loaded import Loaded

Parsed = TypeVar("Parsed")  # what an endpoint's parse step makes of its body
Outcome = TypeVar("Outcome")  # what its postprocess step makes of the outputs

Decode = Callable[[int, int, str], Awaitable[dict[str, np.ndarray]]]  # (start, stop, the lane)
Timing = dict[str, float | int]  # the `timing` every answer carries


@dataclass(frozen=True)
class ModelRef:
    """A model by name (None: the server's default) and version (None: the one served)."""

    name: str | None = None
    version: str | None = None

    @property
    def named(self) -> bool:
        return self.name is not None or self.version is not None

    def over(self, other: ModelRef) -> ModelRef:
        """This reference with `other`'s fields where this one leaves them out (a body's over the URL's)."""
        return ModelRef(self.name or other.name, self.version or other.version)


@dataclass(frozen=True)
class Call(Generic[Parsed]):
    """One request as a transport hands it over: who waits (`caller`), the model its URL names, and
    `read()`, which reads the body into the endpoint's typed request (awaited by parse, after
    admission: reading is the cost a full queue must not pay)."""

    caller: Caller
    read: Callable[[], Awaitable[Parsed]]
    model: ModelRef = field(default_factory=ModelRef)


@dataclass(frozen=True)
class Work:
    """`count` pairs to compute; decode(start, stop, lane) -> the model's inputs for rows [start, stop),
    each (stop - start, ...) float32 (a realtime request's images are decoded ahead of bulk ones).
    Decoding is where the cost is, so it runs after admission.
    `priority`: the batcher's lane when the body names one (a v2 parameter), else the caller's."""

    count: int
    decode: Decode
    priority: str | None = None


class Endpoint(ABC, Generic[Parsed, Outcome]):
    """One endpoint family's own steps. `name`: its name in /stats and /metrics. `chunk`: pairs per
    submission at most (a registration of many references), else all at once."""

    name: str = ""
    chunk: int | None = None

    async def parse(self, call: Call[Parsed]) -> Parsed:
        """The typed request, as the transport read it (its format is the transport's: JSON or
        multipart, a protobuf message); an endpoint adds the checks that are its own."""
        return await call.read()

    def model_of(self, parsed: Parsed) -> ModelRef:  # noqa: ARG002 - a body that names no model
        """The model the body names, if any (it wins over the URL's)."""
        return ModelRef()

    @abstractmethod
    def work(self, loaded: Loaded, parsed: Parsed) -> Work: ...

    @abstractmethod
    async def postprocess(self, loaded: Loaded, parsed: Parsed, outputs: dict[str, np.ndarray]) -> Outcome: ...

    @abstractmethod
    def answer(self, loaded: Loaded, parsed: Parsed, outcome: Outcome, timing: Timing) -> Any: ...
