"""The ONNX Runtime engine: owns the InferenceSession; `infer` is what the batcher calls."""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from service.bundle import Bundle

logger = logging.getLogger(__name__)

GPU_PROVIDERS = ("TensorrtExecutionProvider", "CUDAExecutionProvider")


def resolve_providers(requested: str) -> list[str]:
    """'auto' -> CUDA (when this onnxruntime build has it) then CPU; else the named list, validated."""
    available = ort.get_available_providers()
    if requested.strip().lower() == "auto":
        chosen = [p for p in ("CUDAExecutionProvider",) if p in available]
        return [*chosen, "CPUExecutionProvider"]
    names = [p.strip() for p in requested.split(",") if p.strip()]
    aliases = {"cpu": "CPUExecutionProvider", "cuda": "CUDAExecutionProvider",
               "tensorrt": "TensorrtExecutionProvider"}
    names = [aliases.get(n.lower(), n) for n in names]
    missing = [n for n in names if n not in available]
    if missing:
        raise ValueError(f"execution providers {missing} are not in this onnxruntime build "
                         f"(available: {available})")
    return names if "CPUExecutionProvider" in names else [*names, "CPUExecutionProvider"]


class OnnxEngine:
    def __init__(self, bundle: Bundle, model_path: Path, providers: list[str], intra_op_threads: int = 0,
                 variant: str = "fp32") -> None:
        self.bundle = bundle
        self.model_path = model_path
        self.variant = variant
        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        if intra_op_threads:
            options.intra_op_num_threads = intra_op_threads
        start = time.perf_counter()
        self.session = ort.InferenceSession(str(model_path), sess_options=options, providers=providers)
        self.load_seconds = time.perf_counter() - start
        m = bundle.manifest
        self.input_names = {"visual": m.inputs.visual.onnx_name, "tactile": m.inputs.tactile.onnx_name}
        self.output_names = [m.outputs.embedding.onnx_name, *(h.onnx_name for h in m.outputs.heads)]
        self.intra_op_threads = intra_op_threads or os.cpu_count() or 1
        logger.info("engine: %s (%s) on %s in %.2fs", model_path.name, variant,
                    self.session.get_providers(), self.load_seconds)

    def infer(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """{"visual": (B,3,H,W), "tactile": (B,3,H,W)} float32 -> {onnx output name: (B, ...)}."""
        feeds = {self.input_names[k]: np.ascontiguousarray(v, dtype=np.float32) for k, v in inputs.items()}
        values = self.session.run(self.output_names, feeds)
        return dict(zip(self.output_names, values, strict=True))

    def warm_up(self, batch_sizes: list[int]) -> dict[int, float]:
        """Run once per batch size (allocations, kernel choice); returns ms per call."""
        size = self.bundle.visual_spec.size
        timings = {}
        for b in batch_sizes:
            zeros = np.zeros((b, 3, *size), np.float32)
            start = time.perf_counter()
            self.infer({"visual": zeros, "tactile": zeros})
            timings[b] = (time.perf_counter() - start) * 1000
        return timings

    def info(self) -> dict[str, Any]:
        return {"runtime": f"onnxruntime {ort.__version__}", "providers": self.session.get_providers(),
                "variant": self.variant, "intra_op_threads": self.intra_op_threads,
                "model_file": self.model_path.name}
