"""The inference runtimes, registered in one place (`RUNTIMES`): everything else asks this module.

A runtime is one engine module (service/engines/<name>_engine.py) and one `Runtime` entry here:
the selection's checks and ranking, the probe's candidates and versions, and Triton's platform name
all derive from the entries. Its name and precisions are among service.runtime_names', which the
settings validate VITAPES_RUNTIME and VITAPES_PRECISION against (a leaf, so that the settings need
not import this package, which imports them); an entry checks that it is. The engine module is
imported on first use only (opening an engine, reading its version, or for a GPU runtime asking
what its build serves), so an optional runtime costs nothing where it is not served.

The bundle format (vitapes_bundle) names the runtimes of its precision checks itself: it cannot
import the service.
"""

from __future__ import annotations

import importlib
import importlib.util
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, cast

from service.runtime_names import PRECISIONS, RUNTIME_NAMES

if TYPE_CHECKING:
    from pathlib import Path

    from service.engines.base import Engine
    from service.settings import Settings
    from vitapes_bundle.bundle import Bundle


class EngineModule(Protocol):
    """What every runtime's engine module offers the registry."""

    def build(self, settings: Settings, bundle: Bundle, model_path: Path, precision: str, streams: int) -> Engine:
        """Open `model_path` at `precision` with `streams` batches in flight."""

    def version(self) -> str:
        """The runtime's version (part of the probe's cache key: new versions are measured again)."""


class GpuEngineModule(EngineModule, Protocol):
    """What a runtime with GPU execution adds: what its build can serve depends on the build."""

    def gpu_available(self, settings: Settings) -> bool:
        """A GPU this build and the settings would run on (then the GPU ranking decides)."""

    def cannot_serve(self, precision: str) -> str | None:
        """Why this build cannot serve a precision the runtime lists (a GPU-only one), or None."""


@dataclass(frozen=True)
class Runtime:
    """One runtime: its VITAPES_RUNTIME name, Triton's platform name, the precisions it can serve
    at all, the package it needs and the engine module that wraps it.

    `streams`: it can run several batches at once on separate streams of one compiled model, which
    the probe times too. `gpu`: its module is a `GpuEngineModule`, asked (and so imported) whenever
    the selection runs; a CPU-only runtime's module is imported only to open or version it."""

    name: str
    platform: str
    precisions: frozenset[str]
    package: str
    module: str
    streams: bool = False
    gpu: bool = False

    def __post_init__(self) -> None:
        # The settings accept only the leaf's names: a runtime missing there could never be asked for.
        if self.name not in RUNTIME_NAMES or not self.precisions <= set(PRECISIONS):
            raise ValueError(
                f"runtime {self.name!r} with {sorted(self.precisions)}: its name and precisions must be "
                f"among service/runtime_names.py's ({', '.join(RUNTIME_NAMES)}; {', '.join(PRECISIONS)})"
            )

    def installed(self) -> bool:
        """Importable here, found without importing it (an import can take seconds and memory)."""
        return importlib.util.find_spec(self.package) is not None

    def cannot_serve(self, precision: str) -> str | None:
        """Why this process cannot serve `precision` on this runtime, or None."""
        if not self.installed():
            return f"the {self.package} package is not installed"
        if precision not in self.precisions:
            return no_path(self.name, precision)
        return self._gpu_module().cannot_serve(precision) if self.gpu else None

    def gpu_available(self, settings: Settings) -> bool:
        return self.gpu and self.installed() and self._gpu_module().gpu_available(settings)

    def open(self, settings: Settings, bundle: Bundle, model_path: Path, precision: str, streams: int) -> Engine:
        """The engine, importing the runtime now if nothing did before."""
        return self._module().build(settings, bundle, model_path, precision, streams)

    def version(self) -> str | None:
        """Its version, or None where it is not installed."""
        return self._module().version() if self.installed() else None

    def _module(self) -> EngineModule:
        return cast(EngineModule, importlib.import_module(self.module))

    def _gpu_module(self) -> GpuEngineModule:
        return cast(GpuEngineModule, importlib.import_module(self.module))


# Adding a runtime: its engine module (an EngineModule), its name in service/runtime_names.py, its
# line here, its place in RANKINGS, and where its precision checks need their own files, the bundle
# format.
RUNTIMES = (
    Runtime(
        "onnxruntime",
        "onnxruntime_onnx",
        frozenset({"fp32", "int8", "fp16"}),
        "onnxruntime",
        "service.engines.onnxruntime_engine",
        gpu=True,
    ),
    Runtime(
        "openvino",
        "openvino",
        frozenset({"fp32", "bf16", "int8"}),
        "openvino",
        "service.engines.openvino_engine",
        streams=True,
    ),
)

# The order `auto` serves in where nothing is measured, per machine class (service.engines.selection
# says which class a machine is; docs/performance.md has the figures): with int8 or bf16 hardware
# (AMX, VNNI) OpenVINO's int8 and bf16 led by far; on the AVX2-only CPUs measured, ONNX Runtime's
# own int8 file (dynamic quantisation) led on a Zen 3 and tied fp32 on a first-generation Zen, and
# OpenVINO's int8 lost to fp32 on both. openvino fp32 comes last where onnxruntime fp32 (the
# reference, which always runs) is ahead of it: it is then reached only with VITAPES_RUNTIME=openvino.
# On a GPU onnxruntime's CUDA/TensorRT providers.
RANKINGS: dict[str, tuple[tuple[str, str], ...]] = {
    "accelerated": (
        ("openvino", "int8"),
        ("openvino", "bf16"),
        ("onnxruntime", "int8"),
        ("onnxruntime", "fp32"),
        ("openvino", "fp32"),
    ),
    "avx2": (
        ("onnxruntime", "int8"),
        ("onnxruntime", "fp32"),
        ("openvino", "fp32"),
        ("openvino", "int8"),
        ("openvino", "bf16"),
    ),
    "gpu": (("onnxruntime", "fp32"),),
}


def runtimes() -> tuple[Runtime, ...]:
    return RUNTIMES


def names() -> tuple[str, ...]:
    """The runtimes VITAPES_RUNTIME may name besides auto."""
    return tuple(r.name for r in RUNTIMES)


def get(name: str) -> Runtime:
    """The runtime of that name; a ValueError that says which exist otherwise."""
    found = next((r for r in RUNTIMES if r.name == name), None)
    if found is None:
        raise ValueError(f"no runtime named {name!r}; the runtimes are {', '.join(names())}")
    return found


def platform(runtime_name: str) -> str:
    """Triton's (and KServe's) name of the runtime's backend, as its model metadata reports it."""
    return get(runtime_name).platform


def serving(precision: str) -> tuple[str, ...]:
    """The runtimes that list `precision`, in registration order."""
    return tuple(r.name for r in RUNTIMES if precision in r.precisions)


def ranking(machine: str) -> tuple[tuple[str, str], ...]:
    """The (runtime, precision) order `auto` tries on a machine class: accelerated, avx2 or gpu."""
    return RANKINGS[machine]


def no_path(runtime_name: str, precision: str) -> str:
    """Why a runtime cannot serve a precision it does not list, and which runtimes can."""
    others = [n for n in serving(precision) if n != runtime_name]
    hint = f" (VITAPES_RUNTIME={' or '.join(others)} serves {precision})" if others else ""
    return f"{runtime_name} has no {precision} path on the CPU{hint}"
