"""OpenVINO on the CPU: reads the bundle's ONNX file (fp32, or its int8 QDQ model); bf16 through the
inference-precision hint (AMX or AVX-512 BF16 where the CPU has them).

Static shapes for batch 1 and the max batch (compiled at start-up; OpenVINO plans memory and picks
kernels per shape, which ran faster than a dynamic-shape model at both sizes: docs/performance.md),
with a dynamic-shape model for the sizes between. Only those two: every static model costs memory
(one per batch size would several-fold the idle service's), and a lone client (batch 1) and
saturation (max batch) are where the speed matters. Each compiled model keeps a small pool of infer
requests so that several engine workers can run batches at once (with the THROUGHPUT hint, on
separate streams).

The registry's engine module for the runtime "openvino" (service/engines/registry.py): `build` and
`version`; imported only when an OpenVINO engine is opened or versioned.
"""

from __future__ import annotations

import logging
import queue
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import openvino as ov

from service.engines.base import Engine
from vitapes_bundle.bundle import Bundle

if TYPE_CHECKING:
    from service.settings import Settings

logger = logging.getLogger(__name__)

NAME = "openvino"

HINT_PRECISION = {"fp32": "f32", "bf16": "bf16", "int8": "bf16"}  # int8's non-quantised ops run in bf16


class _Compiled:
    """A compiled model and a pool of its infer requests (one per concurrent caller)."""

    def __init__(self, compiled: ov.CompiledModel, requests: int) -> None:
        self.compiled = compiled
        self.pool: queue.Queue[ov.InferRequest] = queue.Queue()
        for _ in range(requests):
            self.pool.put(compiled.create_infer_request())

    def run(self, feeds: dict[str, np.ndarray], outputs: list[str]) -> list[np.ndarray]:
        request = self.pool.get()
        try:
            result = request.infer(feeds, share_inputs=True)
            return [np.array(result[self.compiled.output(name)]) for name in outputs]
        finally:
            self.pool.put(request)


class OpenVinoEngine(Engine):
    def __init__(
        self,
        bundle: Bundle,
        model_path: Path,
        precision: str,
        threads: int = 0,
        max_batch: int = 8,
        streams: int = 1,
        static_shapes: bool = True,
    ) -> None:
        super().__init__(bundle, model_path, precision)
        if precision not in HINT_PRECISION:
            raise ValueError(f"{NAME} serves fp32, bf16 or int8, not {precision!r}")
        self.threads, self.streams = threads, streams
        self.config: dict[str, Any] = {
            "INFERENCE_PRECISION_HINT": HINT_PRECISION[precision],
            "PERFORMANCE_HINT": "THROUGHPUT" if streams > 1 else "LATENCY",
            "NUM_STREAMS": str(streams),
        }
        if threads:
            self.config["INFERENCE_NUM_THREADS"] = threads
        start = time.perf_counter()
        core = ov.Core()
        model = core.read_model(str(model_path))
        self._dynamic = _Compiled(core.compile_model(model, "CPU", self.config), streams)
        self._static: dict[int, _Compiled] = {}
        if static_shapes:
            for b in sorted({1, max_batch}):
                self._static[b] = _Compiled(core.compile_model(self._reshaped(model, b), "CPU", self.config), streams)
        self.load_seconds = time.perf_counter() - start
        logger.info(
            "%s: %s (%s, %s) in %.2fs",
            NAME,
            model_path.name,
            precision,
            f"static batch {sorted(self._static)}" if static_shapes else "dynamic batch",
            self.load_seconds,
        )

    def _reshaped(self, model: ov.Model, batch: int) -> ov.Model:
        clone = model.clone()
        shapes = {}
        for port in clone.inputs:
            dims = list(port.get_partial_shape())
            shapes[port.get_any_name()] = ov.PartialShape([batch, *dims[1:]])
        clone.reshape(shapes)
        return clone

    def _run(self, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        batch = len(next(iter(feeds.values())))
        return self._static.get(batch, self._dynamic).run(feeds, self.output_names)

    def info(self) -> dict[str, Any]:
        return {
            "runtime": NAME,
            "version": ov.get_version(),
            "precision": self.precision,
            "device": "CPU",
            "threads": self.threads or "all",
            "streams": self.streams,
            "performance_hint": self.config["PERFORMANCE_HINT"],
            "inference_precision": self.config["INFERENCE_PRECISION_HINT"],
            "shapes": f"static {sorted(self._static)}, dynamic otherwise" if self._static else "dynamic",
            "model_file": self.model_path.name,
            "load_seconds": round(self.load_seconds, 2),
        }


def build(settings: Settings, bundle: Bundle, model_path: Path, precision: str, streams: int) -> Engine:
    """The registry's factory: static shapes up to VITAPES_MAX_BATCH_SIZE, `streams` streams."""
    return OpenVinoEngine(
        bundle, model_path, precision, settings.intra_op_threads, settings.max_batch_size, streams=streams
    )


def version() -> str:
    return str(ov.get_version())
