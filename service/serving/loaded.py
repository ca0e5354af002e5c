"""One version of one model as the service serves it: its engine, batcher, preprocessor and gallery."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from service.engines import Choice, Engine
from service.gallery import Gallery
from service.serving.batcher import DynamicBatcher
from service.serving.preprocessor import Preprocessor
from service.serving.stage_cpu import StageCpu
from vitapes_bundle.bundle import Bundle


@dataclass
class Loaded:
    """One version of one model, as served: its engine, batcher, preprocessor and gallery."""

    bundle: Bundle
    engine: Engine
    choice: Choice
    batcher: DynamicBatcher
    gallery: Gallery
    preprocessor: Preprocessor
    warmup_ms: dict[int, float] = field(default_factory=dict)
    in_flight: int = 0  # requests admitted on this version and not yet answered (a swap waits for them)

    @property
    def cpu(self) -> StageCpu:
        """CPU time by stage (/stats' `cpu_ms`): the preprocessor's clock, which the request path's
        parse and the endpoints' postprocess add to as well."""
        return self.preprocessor.cpu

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
