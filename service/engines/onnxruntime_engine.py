"""ONNX Runtime: CPU (fp32, or the bundle's int8 QDQ model), CUDA and TensorRT when this build has them.

The registry's engine module for the runtime "onnxruntime" (service/engines/registry.py): `build`,
`version`, and, this being a runtime with GPU builds, `gpu_available` and `cannot_serve`.
"""

from __future__ import annotations

import logging
import os
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import onnxruntime as ort

from service.engines import registry
from service.engines.base import Engine
from vitapes_bundle.bundle import Bundle

if TYPE_CHECKING:
    from service.settings import Settings

logger = logging.getLogger(__name__)

NAME = "onnxruntime"

ALIASES = {"cpu": "CPUExecutionProvider", "cuda": "CUDAExecutionProvider", "tensorrt": "TensorrtExecutionProvider"}
GPU_ORDER = ("TensorrtExecutionProvider", "CUDAExecutionProvider")


def gpu_providers() -> list[str]:
    """The GPU execution providers this onnxruntime build offers, best first."""
    available = ort.get_available_providers()
    return [p for p in GPU_ORDER if p in available]


def resolve_providers(requested: str) -> list[str]:
    """'auto' -> the GPU providers this build has, then CPU; else the named list, validated."""
    available = ort.get_available_providers()
    if requested.strip().lower() == "auto":
        return [*gpu_providers(), "CPUExecutionProvider"]
    names = [ALIASES.get(p.strip().lower(), p.strip()) for p in requested.split(",") if p.strip()]
    missing = [n for n in names if n not in available]
    if missing:
        raise ValueError(f"execution providers {missing} are not in this onnxruntime build (available: {available})")
    return names if "CPUExecutionProvider" in names else [*names, "CPUExecutionProvider"]


def _provider_options(providers: list[str], precision: str) -> list[tuple[str, dict[str, Any]]]:
    """TensorRT builds fp16 engines itself (no separate model file); its engine cache saves rebuilds."""
    out: list[tuple[str, dict[str, Any]]] = []
    for p in providers:
        opts: dict[str, Any] = {}
        if p == "TensorrtExecutionProvider":
            opts = {
                "trt_fp16_enable": precision == "fp16",
                "trt_engine_cache_enable": True,
                "trt_engine_cache_path": os.path.join(tempfile.gettempdir(), "vitapes-trt"),
            }
        out.append((p, opts))
    return out


class OnnxRuntimeEngine(Engine):
    def __init__(
        self, bundle: Bundle, model_path: Path, precision: str, providers: list[str], threads: int = 0
    ) -> None:
        super().__init__(bundle, model_path, precision)
        if precision not in registry.get(NAME).precisions:
            raise ValueError(registry.no_path(NAME, precision))
        if precision == "fp16" and "TensorrtExecutionProvider" not in providers:
            raise ValueError("fp16 with onnxruntime needs the TensorRT execution provider (a GPU build)")
        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        # Idle engine threads would otherwise spin on the cores that decoding and HTTP need.
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        if threads:
            options.intra_op_num_threads = threads
        start = time.perf_counter()
        self.session = ort.InferenceSession(
            str(model_path), sess_options=options, providers=_provider_options(providers, precision)
        )
        self.load_seconds = time.perf_counter() - start
        self.threads = threads or os.cpu_count() or 1
        logger.info(
            "onnxruntime: %s (%s) on %s in %.2fs",
            model_path.name,
            precision,
            self.session.get_providers(),
            self.load_seconds,
        )

    def _run(self, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        return list(self.session.run(self.output_names, feeds))

    def info(self) -> dict[str, Any]:
        return {
            "runtime": NAME,
            "version": ort.__version__,
            "precision": self.precision,
            "device": "GPU" if self.session.get_providers()[0] in GPU_ORDER else "CPU",
            "providers": self.session.get_providers(),
            "threads": self.threads,
            "model_file": self.model_path.name,
        }


def build(
    settings: Settings,
    bundle: Bundle,
    model_path: Path,
    precision: str,
    streams: int,  # noqa: ARG001 (the registry's signature)
) -> Engine:
    """The registry's factory. `streams` needs nothing here: the batcher's workers call one session
    concurrently, which ONNX Runtime allows."""
    providers = resolve_providers(settings.providers)
    return OnnxRuntimeEngine(bundle, model_path, precision, providers, settings.intra_op_threads)


def version() -> str:
    return str(ort.__version__)


def gpu_available(settings: Settings) -> bool:
    """VITAPES_PROVIDERS=cpu keeps a GPU build on the CPU."""
    return settings.providers.strip().lower() != "cpu" and bool(gpu_providers())


def cannot_serve(precision: str) -> str | None:
    """fp16 runs only where TensorRT builds its fp16 engines (a GPU build)."""
    if precision == "fp16" and "TensorrtExecutionProvider" not in gpu_providers():
        return "fp16 is served by onnxruntime's TensorRT provider (a GPU build of onnxruntime)"
    return None
