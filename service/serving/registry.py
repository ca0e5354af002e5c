"""The models this server serves, by name, each with its own engine, batcher (queue and bound),
preprocessor and gallery (a `Loaded`), loaded from the model repository (service/serving/repository.py),
swapped for a new version and unloaded while the server serves: Triton's repository extension.

A load verifies the bundle (sha256 of every file, the precision gates), opens and warms its engine
and starts its batcher, off the event loop and beside the version being served. Then the new
version is swapped in at once: requests admitted from then on go to it; those admitted before finish
on the old one, which is then stopped and freed. A load that fails leaves the served version in
place, and the model's slot says why (`/models`, and the load's answer).

The engines share one set of engine slots (service/serving/batcher.py `EngineSlots`): the cores
are not the models' to split, so on a 2-core machine one engine call runs at a time, with every
core, and the models' batchers take turns. There are VITAPES_ENGINE_WORKERS slots, or as many as
the model served with the most workers has (the probe may choose a runtime's streams for one).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from dataclasses import dataclass, field
from typing import Any

from service.engines import open_engine
from service.errors import BundleError, DomainError, LoadFailed, NotReady, UnknownModel
from service.gallery import open_gallery
from service.serving.batcher import DynamicBatcher, EngineSlots
from service.serving.loaded import Loaded
from service.serving.metrics import Metrics
from service.serving.preprocessor import Preprocessor
from service.serving.process_memory import hand_back
from service.serving.repository import Entry, model_entry, scan
from service.settings import DEFAULT_MODEL_NAME, Settings, cores_available
from vitapes_bundle.bundle import load_bundle

logger = logging.getLogger(__name__)


@dataclass
class ModelSlot:
    """One model's place in the server: the version served, or why none is."""

    name: str
    state: str = "unloaded"  # loading (nothing served yet), ready, failed (nothing served), unloaded
    loaded: Loaded | None = None
    entry: Entry | None = None  # where the served version came from
    loading: str | None = None  # the version being loaded beside the served one
    error: str | None = None  # why the last load failed
    failed_stamp: tuple[str, int] | None = None  # the repository entry that failed (a poll waits for another)
    memory_bytes: int | None = None  # resident memory the served version took when it loaded
    retiring: list[str] = field(default_factory=list)  # old versions finishing their work

    def describe(self) -> dict[str, Any]:
        loaded = self.loaded
        return {
            "name": self.name,
            "version": loaded.bundle.manifest.version if loaded else None,
            "state": self.state,
            "path": str(self.entry.path) if self.entry else None,
            "engine": None if loaded is None else {k: loaded.engine.info()[k] for k in ("runtime", "precision")},
            "memory_bytes": self.memory_bytes,
            "loading": self.loading,
            "retiring": list(self.retiring),
            "error": self.error,
        }


def build(settings: Settings, metrics: Metrics, entry: Entry, slots: EngineSlots) -> Loaded:
    """Verify the bundle, open and warm its engine, and make its batcher, preprocessor and gallery."""
    bundle = load_bundle(entry.path).with_sensor_frames(settings.sensor_frames)
    if bundle.name != entry.name:
        raise BundleError(f"{entry.path}: its manifest now names {bundle.name!r}, not {entry.name!r}")
    engine, choice = open_engine(settings, bundle)
    warm = engine.warm_up(list(range(1, settings.max_batch_size + 1))) if settings.warmup else {}
    gallery = open_gallery(settings, bundle)
    name = bundle.name
    batcher = DynamicBatcher(
        engine.infer,
        max_batch_size=settings.max_batch_size,
        max_delay_ms=settings.max_delay_ms,
        max_queue_pairs=settings.max_queue_pairs,
        workers=choice.workers,  # the probe may have chosen the runtime's streams
        engine_timeout_s=settings.engine_timeout_s,
        max_realtime_pairs=settings.max_realtime_pairs or None,
        bulk_pairs_under_realtime=settings.bulk_pairs_under_realtime,
        on_batch=lambda stats: metrics.observe_batch(stats, name),
        slots=slots,
    )
    preprocessor = Preprocessor(bundle, settings.image_limits(), settings.decode_threads or cores_available())
    metrics.add_model(name)
    return Loaded(bundle, engine, choice, batcher, gallery, preprocessor, warmup_ms=warm)


def offered(settings: Settings) -> tuple[dict[str, Entry], list[str]]:
    """The models this server's settings offer: VITAPES_MODEL_DIR's one bundle when it is set, else
    every model of VITAPES_MODEL_REPOSITORY; and the problems found."""
    if settings.single_model:
        entry = model_entry(settings.model_dir) if settings.model_dir.is_dir() else None
        if entry is None:
            return {}, [f"{settings.model_dir} holds no bundle (VITAPES_MODEL_DIR)"]
        return {entry.name: entry}, []
    return scan(settings.model_repository)


def default_name(settings: Settings, names: list[str]) -> str:
    """VITAPES_DEFAULT_MODEL; else the shipped default if offered; else the first by name."""
    if settings.default_model:
        return settings.default_model
    return DEFAULT_MODEL_NAME if DEFAULT_MODEL_NAME in names or not names else sorted(names)[0]


class Registry:
    def __init__(self, settings: Settings, metrics: Metrics) -> None:
        self.settings, self.metrics = settings, metrics
        self.slots: dict[str, ModelSlot] = {}
        self.default = ""
        self.engine_slots = EngineSlots(settings.engine_workers)
        self.problems: list[str] = []  # of the last repository scan
        self._locks: dict[str, asyncio.Lock] = {}
        self._retiring: set[asyncio.Task[None]] = set()

    # -- serving ----------------------------------------------------------------------------------
    def get(self, name: str | None = None, version: str | None = None) -> Loaded:
        """The served version of `name` (the default model when None), or UnknownModel / NotReady."""
        name = name or self.default
        slot = self.slots.get(name)
        if slot is None:
            raise UnknownModel(f"no model named {name!r}; this server serves {', '.join(sorted(self.slots)) or 'none'}")
        if slot.loaded is None:
            if slot.state == "loading":
                raise NotReady(f"model {name!r} is still loading; retry shortly")
            why = f": {slot.error}" if slot.error else ""
            raise UnknownModel(
                f"model {name!r} is {slot.state}{why}; load it with POST /v2/repository/models/{name}/load"
            )
        served = slot.loaded.bundle.manifest.version
        if version and version != served:
            raise UnknownModel(f"model {name!r} has no version {version!r} loaded; it serves {served!r}")
        return slot.loaded

    def loaded(self) -> list[Loaded]:
        return [s.loaded for s in self.slots.values() if s.loaded is not None]

    def index(self) -> list[dict[str, Any]]:
        """Every model offered or served: Triton's repository index, with this server's details."""
        found, self.problems = offered(self.settings)
        names = sorted(set(found) | set(self.slots))
        out = []
        for name in names:
            slot = self.slots.get(name, ModelSlot(name))
            entry = found.get(name)
            row = slot.describe()
            row["default"] = name == self.default
            row["offered"] = None if entry is None else {"version": entry.version, "path": str(entry.path)}
            out.append(row)
        return out

    # -- loading ----------------------------------------------------------------------------------
    async def start(self) -> None:
        """Load every model offered; the default one must load, the others may fail (and say why)."""
        found, self.problems = offered(self.settings)
        for problem in self.problems:
            logger.error("model repository: %s", problem)
        if not found:
            where = self.settings.model_dir if self.settings.single_model else self.settings.model_repository
            raise RuntimeError(f"no model to serve in {where}: {'; '.join(self.problems) or 'no bundle found'}")
        self.default = default_name(self.settings, list(found))
        if self.default not in found:
            raise RuntimeError(
                f"VITAPES_DEFAULT_MODEL={self.default!r} is not in the repository; it offers {', '.join(sorted(found))}"
            )
        for name in [self.default, *sorted(n for n in found if n != self.default)]:
            try:
                await self.load(name, found[name])
            except LoadFailed:
                if name == self.default:
                    raise
                logger.error("model %s not served: %s", name, self.slots[name].error)

    async def load(self, name: str, entry: Entry | None = None) -> ModelSlot:
        """Load (or reload) `name` from what the repository offers now, and swap it in."""
        lock = self._locks.setdefault(name, asyncio.Lock())
        async with lock:
            if entry is None:
                found, self.problems = offered(self.settings)
                entry = found.get(name)
                if entry is None:
                    raise UnknownModel(f"the repository offers no model {name!r}; it offers {', '.join(sorted(found))}")
            slot = self.slots.setdefault(name, ModelSlot(name))
            slot.loading = entry.label
            if slot.loaded is None:
                slot.state = "loading"
            before = _rss()
            started = time.monotonic()
            try:
                new = await asyncio.to_thread(build, self.settings, self.metrics, entry, self.engine_slots)
                await new.batcher.start()
            except Exception as exc:  # a bad bundle, an engine that cannot open: the old one serves on
                message = exc.message if isinstance(exc, DomainError) else f"{type(exc).__name__}: {exc}"
                slot.error = f"loading {entry.label} from {entry.path} failed: {message}"
                slot.failed_stamp = entry.stamp
                slot.loading, slot.state = None, "ready" if slot.loaded else "failed"
                logger.error("%s", slot.error)
                raise LoadFailed(slot.error) from None
            old, slot.loaded, slot.entry = slot.loaded, new, entry
            slot.state, slot.error, slot.loading, slot.failed_stamp = "ready", None, None, None
            slot.memory_bytes = max(0, _rss() - before)
            logger.info(
                "model %s %s loaded from %s in %.1f s%s",
                name,
                entry.version,
                entry.path,
                time.monotonic() - started,
                f", replacing {old.bundle.manifest.version}" if old else "",
            )
        if old is not None:
            self._retire_later(slot, old)
        return slot

    async def unload(self, name: str) -> ModelSlot:
        lock = self._locks.setdefault(name, asyncio.Lock())
        async with lock:
            slot = self.slots.get(name)
            if slot is None or slot.loaded is None:
                raise UnknownModel(f"model {name!r} is not loaded")
            old, slot.loaded, slot.state, slot.memory_bytes = slot.loaded, None, "unloaded", None
            logger.info("model %s %s unloaded", name, old.bundle.manifest.version)
        self._retire_later(slot, old)
        return slot

    async def poll(self) -> None:
        """Every VITAPES_REPOSITORY_POLL_S: load what is new or changed, unload what is gone."""
        found, self.problems = offered(self.settings)
        for name, entry in found.items():
            slot = self.slots.get(name)
            changed = slot is None or slot.entry is None or slot.entry.stamp != entry.stamp
            if not changed or (slot is not None and (slot.loading or slot.failed_stamp == entry.stamp)):
                continue  # unchanged, being loaded, or this very entry failed already: wait for another
            with contextlib.suppress(LoadFailed):  # logged, and kept in the slot
                await self.load(name, entry)
        for name, slot in list(self.slots.items()):
            if name not in found and slot.loaded is not None and name != self.default:
                await self.unload(name)

    # -- retiring ---------------------------------------------------------------------------------
    def _retire_later(self, slot: ModelSlot, old: Loaded) -> None:
        label = old.bundle.manifest.version
        slot.retiring.append(label)
        task = asyncio.create_task(self._retire(slot, old, label))
        self._retiring.add(task)
        task.add_done_callback(self._retiring.discard)

    async def _retire(self, slot: ModelSlot, old: Loaded, label: str) -> None:
        """Let the requests admitted on an old version finish on it, then stop it and free it."""
        end = time.monotonic() + self.settings.drain_s
        while old.in_flight and time.monotonic() < end:
            await asyncio.sleep(0.01)
        await old.batcher.stop(max(0.0, end - time.monotonic()))
        await asyncio.to_thread(close_loaded, old)
        del old  # the last reference: the engine's session goes with it
        await asyncio.to_thread(hand_back)
        slot.retiring.remove(label)
        logger.info("model %s %s retired", slot.name, label)

    async def drained(self) -> None:
        """Wait for every old version being retired."""
        while self._retiring:
            await asyncio.gather(*self._retiring, return_exceptions=True)

    async def stop(self) -> None:
        await self.drained()
        for slot in self.slots.values():
            if slot.loaded is not None:
                await slot.loaded.batcher.stop(self.settings.drain_s)
                await asyncio.to_thread(close_loaded, slot.loaded)
                slot.loaded = None


def close_loaded(loaded: Loaded) -> None:
    """Stop a version's threads and close its store (its engine goes with its last reference)."""
    loaded.preprocessor.close()
    loaded.gallery.close()


def _rss() -> int:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * 4096
    except OSError:
        return 0
