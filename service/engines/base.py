"""The engine interface: `infer(inputs) -> outputs`, `warm_up(batch_sizes)`, `info()`."""

from __future__ import annotations

import abc
import time
from pathlib import Path
from typing import Any

import numpy as np

from vitapes_bundle.bundle import Bundle


class Engine(abc.ABC):
    """One loaded model file on one runtime. Subclasses implement `_run` and `info`.

    `infer` maps the service's modality names to the graph's input names (from the manifest) and
    returns outputs by ONNX output name, each with one row per input pair."""

    def __init__(self, bundle: Bundle, model_path: Path, precision: str) -> None:
        self.bundle, self.model_path, self.precision = bundle, model_path, precision
        self.signature = bundle.signature
        self.input_names = self.signature.input_names
        self.output_names = self.signature.output_names
        self.load_seconds = 0.0

    @abc.abstractmethod
    def _run(self, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        """Graph input name -> array; returns the arrays of `self.output_names`, in that order."""

    @abc.abstractmethod
    def info(self) -> dict[str, Any]:
        """What /model and /stats show about the engine."""

    def infer(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """{"visual": (B,3,H,W), "tactile": (B,C,H,W)} float32 -> {onnx output name: (B, ...)}."""
        feeds = {self.input_names[k]: np.ascontiguousarray(v, dtype=np.float32) for k, v in inputs.items()}
        return dict(zip(self.output_names, self._run(feeds), strict=True))

    def warm_up(self, batch_sizes: list[int]) -> dict[int, float]:
        """Run once per batch size (allocations, kernel choice, compilation); returns ms per call."""
        timings = {}
        for b in batch_sizes:
            start = time.perf_counter()
            self.infer({k: np.zeros((b, *t.shape), np.float32) for k, t in self.signature.inputs.items()})
            timings[b] = (time.perf_counter() - start) * 1000
        return timings
