"""What /predict, /embed and a stream's frame ask: image pairs and the options of the answer."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from typing_extensions import override

from service.serving.endpoint import Endpoint, ModelRef, Outcome, Work
from service.serving.loaded import Loaded
from service.serving.preprocessor import RawPair

FrameId = str | int | None  # a stream frame's `id`, echoed in its answer


@dataclass(frozen=True)
class PairRequest:
    """A parsed request of image pairs. `model`: what the body names (it wins over the URL's);
    `priority`: the lane a stream's frame names (an HTTP request names it in a header); `id`: a
    stream frame's, echoed in its answer."""

    pairs: list[RawPair]
    model: ModelRef = field(default_factory=ModelRef)
    top_k: int = 3
    matches: int = 5
    include_embedding: bool = False
    priority: str | None = None
    id: FrameId = None
    prepared: bool = False  # the images come at the input size (vitapes_bundle.preprocess.prepare_png)


def image_work(loaded: Loaded, pairs: list[RawPair], priority: str | None = None, prepared: bool = False) -> Work:
    """The work of encoded image pairs: decoded (in the decode pool) only once admitted."""

    async def decode(start: int, stop: int, lane: str) -> dict[str, np.ndarray]:
        return await loaded.preprocessor.tensors(pairs[start:stop], lane, prepared)

    return Work(len(pairs), decode, priority)


class PairEndpoint(Endpoint[PairRequest, Outcome]):
    """What /predict and /embed share: the model the body names, and its pairs' work."""

    @override
    def model_of(self, parsed: PairRequest) -> ModelRef:
        return parsed.model

    @override
    def work(self, loaded: Loaded, parsed: PairRequest) -> Work:
        return image_work(loaded, parsed.pairs, parsed.priority, parsed.prepared)
