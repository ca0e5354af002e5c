"""The GPU session's settings, its recipe, and the record of its steps (bench/gpu_session.py)."""

from __future__ import annotations

import datetime as dt
import json
import logging
import os
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

logger = logging.getLogger("bench.gpu_session")

SCHEMA = "vitapes-gpu-session/1"
DEFAULT_RUNS = "moderate:2,balanced:0,balanced:1"
# models/SCALING.md, "Not measured yet": the from-scratch recipe of every size.
RECIPE: dict[str, Any] = {
    "steps": 1500,
    "batch_size": 32,
    "lr": 3e-4,
    "warmup_steps": 100,
    "sensor_aug": 0.5,
    "tactile_reference": "gelsight no-contact frame",
    "precision": "fp32 (--no-bf16) in the CPU runs; bf16 autocast here on CUDA",
}


@dataclass(frozen=True)
class Scale:
    """What differs between the real session and the dry run."""

    train_n: int
    eval_n: int
    img_size: int | None  # None: the presets' 224
    batch_size: int
    recipe_steps: int
    warmup_steps: int
    probe_steps: int
    min_steps: int  # fewer planned steps than this: the run is skipped
    bf16: bool
    timing_batches: tuple[int, ...]
    timing_min_s: float
    timing_warmup: int
    timing_budget_s: float
    eval_estimate_s: float  # until the first evaluation is measured
    workers: int


REAL = Scale(
    train_n=8000,
    eval_n=1000,
    img_size=None,
    batch_size=RECIPE["batch_size"],
    recipe_steps=RECIPE["steps"],
    warmup_steps=RECIPE["warmup_steps"],
    probe_steps=60,
    min_steps=100,
    bf16=True,
    timing_batches=(1, 8, 64, 256),
    timing_min_s=0.5,
    timing_warmup=3,
    timing_budget_s=100.0,
    eval_estimate_s=25.0,
    workers=os.cpu_count() or 2,
)
DRY = Scale(
    train_n=48,
    eval_n=32,
    img_size=32,
    batch_size=8,
    recipe_steps=4,
    warmup_steps=1,
    probe_steps=2,
    min_steps=2,
    bf16=False,
    timing_batches=(1, 8),
    timing_min_s=0.02,
    timing_warmup=1,
    timing_budget_s=60.0,
    eval_estimate_s=5.0,
    workers=2,
)


@dataclass(frozen=True)
class Settings:
    out: Path
    work: Path
    dry_run: bool
    budget_s: float
    device: str
    runs: tuple[tuple[str, int], ...]
    threads: int
    compile: bool
    scale: Scale

    @property
    def data(self) -> Path:
        return self.work / "data"

    @property
    def frames(self) -> dict[str, Path]:
        return {sensor: self.work / "frames" / f"{sensor}.png" for sensor in ("gelsight", "gelsight_mini")}


class Skipped(Exception):
    """A step that did not start: the reason goes into its record."""


class Session:
    """The steps' records, the budget, and the files under `out`."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.start = time.monotonic()
        self.deadline = self.start + settings.budget_s
        self.summary: dict[str, Any] = {
            "schema": SCHEMA,
            "dry_run": settings.dry_run,
            "command": " ".join(["python -m bench.gpu_session", *sys.argv[1:]]),
            "started": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
            "budget_s": settings.budget_s,
            "device": settings.device,
            "steps": [],
            "runs": {},
        }

    def remaining(self) -> float:
        return self.deadline - time.monotonic()

    def status(self, name: str) -> str | None:
        return next((s["status"] for s in self.summary["steps"] if s["name"] == name), None)

    def step(
        self, name: str, fn: Callable[[], dict[str, Any]], needs: tuple[str, ...] = (), store: bool = True
    ) -> dict[str, Any] | None:
        """Run `fn` as step `name` unless a step it needs is not done or the budget is spent;
        record its status (`running` while it runs, so that a session killed midway says where) and
        seconds, its payload under summary[name] (with `store`), and rewrite summary.json. A
        payload's `partial_reason` makes the status partial."""
        record: dict[str, Any] = {"name": name, "status": "running"}
        self.summary["steps"].append(record)
        missing = [n for n in needs if self.status(n) not in ("done", "partial")]
        start = time.monotonic()
        payload: dict[str, Any] | None = None
        try:
            if missing:
                raise Skipped(f"needs {', '.join(missing)}")
            if self.remaining() <= 0:
                raise Skipped("session budget spent")
            logger.info("step %s (%.0f s of the budget left)", name, self.remaining())
            self.write()
            payload = fn()
            partial = payload.pop("partial_reason", None)
            record["status"] = "partial" if partial else "done"
            if partial:
                record["reason"] = partial
        except Skipped as exc:
            record.update(status="skipped", reason=str(exc))
        except Exception as exc:
            logger.exception("step %s failed", name)
            record.update(status="failed", error=f"{exc!r}"[:2000], traceback=traceback.format_exc()[-3000:])
        record["seconds"] = round(time.monotonic() - start, 2)
        logger.info("step %s: %s in %.1f s", name, record["status"], record["seconds"])
        if payload is not None and store:
            self.summary[name] = payload
        self.write()
        return payload

    def write_json(self, name: str, value: dict[str, Any]) -> None:
        path = self.settings.out / name
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(value, indent=2) + "\n")
        tmp.replace(path)

    def write(self) -> None:
        self.summary["elapsed_s"] = round(time.monotonic() - self.start, 2)
        self.summary["files"] = sorted(p.name for p in self.settings.out.iterdir() if p.is_file())
        self.write_json("summary.json", self.summary)
