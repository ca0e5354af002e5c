"""Which runtime and precision to serve: the settings, the bundle's verified precisions, this machine.

`auto` serves a combination that this process can run and that the bundle marks as verified, i.e.
whose measured agreement with ONNX Runtime fp32 meets the accuracy gate (vitapes_bundle.bundle.GATE).
Which of them: the fastest measured on this machine (service.engines.probe; VITAPES_ENGINE_PROBE),
or, where nothing is measured, the first of a ranking per machine class (the registry's RANKINGS).
CPU flags only prune what cannot run. fp32 on the reference runtime is always allowed. An explicit
runtime/precision is honoured even when unverified (with a warning); an impossible one is refused
with a message that says why. What each runtime can serve, and how it opens, is the registry's
(service/engines/registry.py): nothing here names a runtime.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

from service.engines import registry
from service.engines.base import Engine
from service.engines.probe import (
    CACHE_FILE,
    THROUGHPUT_STREAMS,
    Measurement,
    cache_key,
    pick,
    probe,
    read_cache,
    write_cache,
)
from service.settings import Settings, cores_available
from vitapes_bundle.bundle import Bundle

logger = logging.getLogger(__name__)

# The CPU flags that make a machine "accelerated" in the registry's RANKINGS (else "avx2").
INT8_HARDWARE = frozenset({"avx512_vnni", "avx_vnni", "amx_int8"})
BF16_HARDWARE = frozenset({"amx_bf16", "avx512_bf16"})


def machine_class(flags: set[str], gpu: bool) -> str:
    """Which of the registry's rankings fits this machine: gpu, accelerated (int8/bf16 hardware) or avx2."""
    if gpu:
        return "gpu"
    return "accelerated" if flags & (INT8_HARDWARE | BF16_HARDWARE) else "avx2"


def ranking(flags: set[str], gpu: bool) -> tuple[tuple[str, str], ...]:
    """The order `auto` tries the combinations in, for a GPU or for a CPU with these flags."""
    return registry.ranking(machine_class(flags, gpu))


@dataclass(frozen=True)
class Choice:
    runtime: str
    precision: str
    model_path: Path
    verified: bool
    reason: str
    measurements: tuple[Measurement, ...] = ()  # the probe's table, when auto measured
    workers: int = 1  # batches in flight (a runtime's streams): the probe winner's, else VITAPES_ENGINE_WORKERS


def cpu_flags() -> set[str]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    for line in text.splitlines():
        if line.startswith("flags"):
            return set(line.split(":", 1)[1].split())
    return set()


def cpu_cannot_run(precision: str, flags: set[str]) -> str | None:
    """Why this CPU cannot run the precision at all, or None. Only impossibility prunes here: int8
    runs on every CPU the runtimes run on (ONNX Runtime's u8s8 kernels need no VNNI); whether it
    pays is for the ranking and the measurement. bf16 without bf16 instructions would be the
    runtime running fp32 under the bf16 name."""
    if precision == "bf16" and not flags & BF16_HARDWARE:
        return f"this CPU has no bf16 instructions ({' or '.join(registry.serving(precision))} would run fp32)"
    return None


def runnable(runtime: str, precision: str, bundle: Bundle) -> str | None:
    """None if this process can run the combination, else why not: the runtime's reasons (not
    installed, no such path, not in this build), then the bundle's (int8 needs its own file)."""
    why = registry.get(runtime).cannot_serve(precision)
    if why is not None:
        return why
    if precision == "int8" and precision not in bundle.manifest.precisions:
        return (
            f"the bundle has no {precision} model (make one with: python -m model_export quantize "
            f"--bundle {bundle.path} --data DIR)"
        )
    return None


def _gpu_available(settings: Settings) -> bool:
    return any(r.gpu_available(settings) for r in registry.runtimes())


def candidates(settings: Settings, bundle: Bundle) -> tuple[list[tuple[str, str]], list[str], bool]:
    """What `auto` may serve, in ranking order; why each other combination was skipped; whether a
    GPU provider decides."""
    flags = cpu_flags()
    gpu = _gpu_available(settings)
    found: list[tuple[str, str]] = []
    skipped: list[str] = []
    for runtime, precision in ranking(flags, gpu):
        if settings.runtime not in ("auto", runtime) or settings.precision not in ("auto", precision):
            continue
        why = runnable(runtime, precision, bundle)
        if why is None and not gpu:
            why = cpu_cannot_run(precision, flags)
        if why is None and not bundle.verified(runtime, precision):
            why = f"the bundle does not mark {runtime} {precision} as verified (accuracy gate)"
        if why is None:
            found.append((runtime, precision))
        else:
            skipped.append(f"{runtime} {precision}: {why}")
    if not found:
        raise ValueError(
            f"no engine fits VITAPES_RUNTIME={settings.runtime} VITAPES_PRECISION={settings.precision}: "
            + "; ".join(skipped)
        )
    return found, skipped, gpu


def _auto(settings: Settings, bundle: Bundle, measurements: list[Measurement] | None) -> Choice:
    found, skipped, gpu = candidates(settings, bundle)
    skip = f"; skipped: {'; '.join(skipped)}" if skipped else ""
    measured = [m for m in measurements or [] if (m.runtime, m.precision) in found]
    workers = settings.engine_workers
    if measured:
        winner, why = pick(measured)
        runtime, precision, reason, workers = winner.runtime, winner.precision, f"auto, {why}", winner.streams
        if winner.streams > 1:
            reason += f"; served with {winner.streams} batches in flight ({runtime}: THROUGHPUT streams)"
    else:
        (runtime, precision), where = found[0], "a GPU provider is present" if gpu else "CPU"
        reason = f"auto: first verified combination of the ranking for this machine ({where}), not measured"
    file = bundle.file_for(precision, runtime)
    return Choice(runtime, precision, file, True, reason + skip, tuple(measured), workers)


def choose(settings: Settings, bundle: Bundle, measurements: list[Measurement] | None = None) -> Choice:
    """The runtime and precision to serve, and why: with `measurements` (the probe's), auto serves
    the measured winner among the combinations it may serve; without, the ranking's first."""
    if settings.runtime == "auto" or settings.precision == "auto":
        return _auto(settings, bundle, measurements)
    runtime, precision = settings.runtime, settings.precision
    why = runnable(runtime, precision, bundle)
    if why is not None:
        raise ValueError(f"cannot serve {runtime} {precision}: {why}")
    verified = bundle.verified(runtime, precision)  # the reference (fp32) counts as verified
    if not verified:
        logger.warning("serving %s %s although the bundle does not mark it as verified", runtime, precision)
    return Choice(
        runtime,
        precision,
        bundle.file_for(precision, runtime),
        verified,
        "set by VITAPES_RUNTIME and VITAPES_PRECISION",
        workers=settings.engine_workers,
    )


def _open(settings: Settings, bundle: Bundle, runtime: str, precision: str, streams: int) -> Engine:
    """The registry's factory, with the file this runtime serves the precision from."""
    model_path = bundle.file_for(precision, runtime)
    return registry.get(runtime).open(settings, bundle, model_path, precision, streams)


def probe_variants(settings: Settings, found: list[tuple[str, str]]) -> list[tuple[str, str, int]]:
    """What the probe times: each candidate with VITAPES_ENGINE_WORKERS' batches in flight, and those
    of a streams runtime also with THROUGHPUT streams where that setting is left to auto and each
    stream would have 2 cores or more. With one core a stream, a lone call takes about twice LATENCY's time (on 2
    cores of a Zen 3: 155 against 96 ms at batch 1), which the batch-1 slack always rules out; timing
    it there only lengthened the first start (20 s of 39)."""
    variants = [(runtime, precision, settings.engine_workers) for runtime, precision in found]
    if "engine_workers" not in settings.model_fields_set and cores_available() >= 2 * THROUGHPUT_STREAMS:
        variants += [(r, p, THROUGHPUT_STREAMS) for r, p in found if registry.get(r).streams]
    return variants


def _measurements(settings: Settings, bundle: Bundle) -> list[Measurement] | None:
    """The probe's table for this machine: cached, or measured now, as VITAPES_ENGINE_PROBE says.
    None where nothing is measured: probe off, an explicit runtime and precision, a GPU, or a
    single candidate."""
    if settings.engine_probe == "off" or not (settings.runtime == "auto" or settings.precision == "auto"):
        return None
    found, _, gpu = candidates(settings, bundle)
    if gpu or len(found) < 2:
        return None
    key = cache_key(settings, bundle)
    cached = read_cache(settings, key) if settings.engine_probe != "always" else None
    variants = probe_variants(settings, found)
    if cached is not None and {(m.runtime, m.precision, m.streams) for m in cached} >= set(variants):
        logger.info("engine probe: the cached measurements of this machine (%s)", settings.data_dir / CACHE_FILE)
        return cached
    if settings.engine_probe == "cached":
        logger.info("engine probe: nothing cached for this machine and VITAPES_ENGINE_PROBE=cached: the ranking")
        return None
    logger.info("engine probe: timing %d combinations at batch 1 and %d", len(variants), settings.max_batch_size)
    measured = probe(variants, lambda r, p, n: _open(settings, bundle, r, p, n), bundle, settings.max_batch_size)
    write_cache(settings, key, measured)
    return measured


def _warn_if_measured_slower(settings: Settings, bundle: Bundle, choice: Choice) -> None:
    """An explicit runtime and precision that this machine's cached table shows losing to another."""
    cached = read_cache(settings, cache_key(settings, bundle))
    mine = next((m for m in cached or [] if (m.runtime, m.precision) == (choice.runtime, choice.precision)), None)
    if cached and mine is not None:
        winner, _ = pick(cached)
        if winner != mine:
            logger.warning(
                "serving %s %s as set, although this machine measured %s %s faster (%s against %s pairs/s at "
                "the max batch; %s)",
                choice.runtime,
                choice.precision,
                winner.runtime,
                winner.precision,
                winner.max_batch_pairs_per_s,
                mine.max_batch_pairs_per_s,
                settings.data_dir / CACHE_FILE,
            )


def open_engine(settings: Settings, bundle: Bundle) -> tuple[Engine, Choice]:
    choice = choose(settings, bundle, _measurements(settings, bundle))
    if settings.runtime != "auto" and settings.precision != "auto":
        _warn_if_measured_slower(settings, bundle, choice)
    engine = _open(settings, bundle, choice.runtime, choice.precision, choice.workers)
    logger.info("engine: %s %s (%s)", choice.runtime, choice.precision, choice.reason)
    return engine, choice
