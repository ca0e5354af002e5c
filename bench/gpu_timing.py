"""PyTorch pairs/s of the scaling table's shapes (Minimal, Moderate, Balanced) at a few batch sizes.

Part of the prepared GPU session (bench/gpu_session.py, which runs it first):

    OUT=out/gpu_session bash bench/gpu_session.sh

Each shape is the project's `ViTaPEs` with random weights (speed does not depend on them), cast to
bf16 (weights and activations) and run under `torch.no_grad`. Per batch size: eager, then on
CUDA the same forward captured once as a CUDA graph and replayed (no per-kernel launch cost), and
with `compile` also `torch.compile(mode="reduce-overhead")`. A row times whole calls: `iterations`
calls back to back, one device synchronisation at the end, after `warmup` calls.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from model_export.config import ViTaPEsConfig, preset
from model_export.model import ViTaPEs

logger = logging.getLogger(__name__)

SHAPES = ("minimal", "moderate", "balanced")
Forward = Callable[[], object]


@dataclass(frozen=True)
class TimingPlan:
    device: str
    shapes: tuple[str, ...] = SHAPES
    batches: tuple[int, ...] = (1, 8, 64, 256)
    img_size: int = 224
    dtype: torch.dtype = torch.bfloat16
    min_seconds: float = 0.5  # timed calls per row: at least this long, after the warm-up
    warmup: int = 3
    max_iterations: int = 2000
    compile: bool = False


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def build(shape: str, plan: TimingPlan) -> tuple[ViTaPEs, ViTaPEsConfig]:
    cfg = preset(shape, img_size=plan.img_size)
    model = ViTaPEs(cfg).eval().to(device=plan.device, dtype=plan.dtype)
    return model, cfg


def inputs(cfg: ViTaPEsConfig, batch: int, plan: TimingPlan) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(batch)
    size = (batch, 3, cfg.img_size, cfg.img_size)
    v, t = torch.randn(size, generator=gen), torch.randn(size, generator=gen)
    return v.to(plan.device, plan.dtype), t.to(plan.device, plan.dtype)


def measure(run: Forward, device: torch.device, plan: TimingPlan) -> tuple[int, float]:
    """(iterations, seconds) of back-to-back calls, enough for `plan.min_seconds`."""
    for _ in range(plan.warmup):
        run()
    synchronize(device)
    start = time.perf_counter()
    run()
    synchronize(device)
    one = max(time.perf_counter() - start, 1e-6)
    n = max(2, min(plan.max_iterations, math.ceil(plan.min_seconds / one)))
    start = time.perf_counter()
    for _ in range(n):
        run()
    synchronize(device)
    return n, time.perf_counter() - start


def graph_forward(model: ViTaPEs, v: torch.Tensor, t: torch.Tensor) -> Forward:
    """The forward on these static inputs captured as one CUDA graph; the returned call replays it."""
    side = torch.cuda.Stream()  # type: ignore[no-untyped-call]
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side):
        for _ in range(3):  # allocations and kernel choices before the capture
            model(v, t)
    torch.cuda.current_stream().wait_stream(side)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        model(v, t)
    return graph.replay


def forwards(model: ViTaPEs, v: torch.Tensor, t: torch.Tensor, plan: TimingPlan) -> dict[str, Callable[[], Forward]]:
    """Mode name -> a maker of its call (made only when the row is timed)."""
    modes: dict[str, Callable[[], Forward]] = {"eager": lambda: lambda: model(v, t)}
    if torch.device(plan.device).type == "cuda":
        modes["cuda_graph"] = lambda: graph_forward(model, v, t)
        if plan.compile:
            compiled = torch.compile(model, mode="reduce-overhead", dynamic=False)
            modes["compiled"] = lambda: lambda: compiled(v, t)
    return modes


def row(shape: str, cfg: ViTaPEsConfig, batch: int, mode: str, iterations: int, seconds: float) -> dict[str, Any]:
    pairs_s = batch * iterations / seconds
    return {
        "shape": shape,
        "D/L/h": f"{cfg.embed_dim}/{cfg.depth}/{cfg.num_heads}",
        "batch": batch,
        "mode": mode,
        "iterations": iterations,
        "seconds": round(seconds, 4),
        "ms_per_call": round(1000 * seconds / iterations, 4),
        "pairs_per_s": round(pairs_s, 2),
        "tflop_per_s": round(pairs_s * cfg.flops_per_pair() / 1e12, 3),
    }


def time_shape(shape: str, plan: TimingPlan, deadline: float) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """(rows, skipped) of one shape at every batch and mode; a row not started by `deadline` is skipped."""
    model, cfg = build(shape, plan)
    device = torch.device(plan.device)
    rows: list[dict[str, Any]] = []
    skipped: list[dict[str, Any]] = []
    with torch.no_grad():
        for batch in plan.batches:
            v, t = inputs(cfg, batch, plan)
            for mode, make in forwards(model, v, t, plan).items():
                where = {"shape": shape, "batch": batch, "mode": mode}
                if time.monotonic() > deadline:
                    skipped.append({**where, "reason": "timing budget spent"})
                    continue
                try:
                    iterations, seconds = measure(make(), device, plan)
                except (RuntimeError, torch.cuda.OutOfMemoryError) as exc:  # one row's failure, not the table's
                    logger.warning("timing %s failed: %s", where, exc)
                    skipped.append({**where, "reason": f"failed: {str(exc)[:300]}"})
                    continue
                rows.append(row(shape, cfg, batch, mode, iterations, seconds))
                logger.info("timing %s: %.1f pairs/s", where, rows[-1]["pairs_per_s"])
    del model
    if device.type == "cuda":
        torch.cuda.empty_cache()
    return rows, skipped


def best_rows(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The fastest mode of each (shape, batch)."""
    best: dict[tuple[str, int], dict[str, Any]] = {}
    for r in rows:
        key = (r["shape"], r["batch"])
        if key not in best or r["pairs_per_s"] > best[key]["pairs_per_s"]:
            best[key] = r
    return [
        {k: r[k] for k in ("shape", "batch", "mode", "pairs_per_s", "ms_per_call", "tflop_per_s")}
        for r in best.values()
    ]


def time_shapes(plan: TimingPlan, deadline: float) -> dict[str, Any]:
    """Every shape's rows, the fastest per (shape, batch), and what was skipped."""
    rows: list[dict[str, Any]] = []
    skipped: list[dict[str, Any]] = []
    for shape in plan.shapes:
        got, missed = time_shape(shape, plan, deadline)
        rows += got
        skipped += missed
    return {
        "dtype": str(plan.dtype).removeprefix("torch."),
        "img_size": plan.img_size,
        "batches": list(plan.batches),
        "shapes": list(plan.shapes),
        "min_seconds_per_row": plan.min_seconds,
        "rows": rows,
        "best": best_rows(rows),
        "skipped": skipped,
    }
