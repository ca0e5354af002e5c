"""One run of predict-recording (the package's docstring says what it does): read, pair, send,
write in order. The frames are read in the event loop, one at a time between the answers' I/O;
requests of `plan.pairs_per_request` pairs, `plan.concurrency` of them in flight, each answer
written once those before it are (so OUT always holds the pairs of a stretch of the recording from
its start, and a rerun goes on after OUT's last stamp). Memory: the pairer's frames (a few within
the slop), the requests in flight and a shard's worth of answers, whatever the recording's length."""

from __future__ import annotations

import asyncio
import contextlib
import os
import time
from collections import Counter, deque
from collections.abc import AsyncGenerator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from service.client.bulk import Plan, Progress, plan_for, retrying, unknown_sensor
from service.client.recordings import RecordingError
from service.client.recordings.answers import Answer, Store
from service.client.recordings.images import check_image, encoded_image
from service.client.recordings.mcap_out import RecordingMcap
from service.client.recordings.pairing import NO_CAMERA, Paired, Pairer, Skipped
from service.client.recordings.parquet_out import RecordingParquet, head_columns
from service.client.recordings.source import Frame, Recording
from service.client.values import Pair
from service.protocol.answers import PredictResponse

if TYPE_CHECKING:
    from service.client.async_client import AsyncVitapesClient

__all__ = ["RecordingSummary", "predict_recording"]

OUTPUTS = (".parquet", ".mcap")
TOP_K, MATCHES = 3, 5  # /predict's defaults: the answers are what /predict gives for the pair


@dataclass(frozen=True)
class Job:
    stamp_ns: int
    camera_stamp_ns: int
    pair: Pair  # the two images as sent


@dataclass(frozen=True)
class Options:
    slop_ns: int
    limit: int | None  # pairs this run computes at most
    sensor: str | None  # what each pair names (a model fed difference frames), else None
    copy: bool  # --with-inputs
    model: tuple[str, str]  # the name and version /model gave: every answer must be of it


@dataclass
class Tally:
    """What this run did with the tactile frames it read."""

    read: int = 0
    before: int = 0  # up to OUT's last answer: done by an earlier run
    computed: int = 0
    skipped: Counter[str] = field(default_factory=Counter)  # reason -> frames
    nearest_ms: tuple[float, float] | None = None  # of the frames skipped with a camera frame too far


@dataclass(frozen=True)
class RecordingSummary:
    out: Path
    rows: int  # answers OUT holds now
    computed: int  # pairs computed in this run
    read: int  # tactile frames read in this run
    total: int  # tactile frames of the recording
    before: int  # of them up to OUT's last answer, done by an earlier run
    skipped: dict[str, int]  # reason -> tactile frames
    nearest_ms: tuple[float, float] | None  # nearest camera frame of those skipped for the slop: min, max
    slop_ms: float
    seconds: float
    plan: Plan
    stopped: bool  # at --limit, with frames left

    @property
    def pairs_per_s(self) -> float:
        return self.computed / self.seconds if self.seconds > 0 else 0.0

    def line(self) -> str:
        skipped = sum(self.skipped.values())
        reasons = ", ".join(f"{n} {self._why(reason)}" for reason, n in sorted(self.skipped.items()))
        stop = "; stopped at --limit: the same command goes on"
        return (
            f"predicted {self.computed} pairs in {self.seconds:.1f} s ({self.pairs_per_s:.2f} pairs/s, "
            f"{self.plan.concurrency} requests of {self.plan.pairs_per_request} pairs in flight); read "
            f"{self.read} of {self.total} tactile frames, {self.before} of them done before; skipped {skipped}"
            f"{': ' + reasons if reasons else ''}; {self.out} holds {self.rows} answers{stop if self.stopped else ''}"
        )

    def _why(self, reason: str) -> str:
        if reason != NO_CAMERA:
            return reason
        far = f", the nearest {self.nearest_ms[0]:.0f}-{self.nearest_ms[1]:.0f} ms away" if self.nearest_ms else ""
        return f"with no camera frame within {self.slop_ms:g} ms{far}"


async def predict_recording(
    client: AsyncVitapesClient,
    recording: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    camera: str,
    tactile: str,
    slop_ms: float = 50.0,
    limit: int | None = None,
    sensor: str | None = None,
    with_inputs: bool = False,
    concurrency: int | None = None,
    pairs_per_request: int | None = None,
    progress: bool = False,
) -> RecordingSummary:
    """Predict every pair of `recording` not yet in `out` (at most `limit` more) into `out`."""
    out = Path(out)
    if out.suffix not in OUTPUTS:
        raise RecordingError(f"--out {out}: want an .parquet or an .mcap file")
    if with_inputs and out.suffix != ".mcap":
        raise RecordingError("a Parquet file holds answers only: --with-inputs is for an .mcap --out")
    if not slop_ms >= 0:  # NaN too
        raise RecordingError(f"--slop-ms {slop_ms:g}: want 0 or more")
    with Recording(recording, camera, tactile) as rec:
        info = await client.model()
        if (why := unknown_sensor(info, sensor)) is not None:
            raise RecordingError(why)
        heads = [str(h["name"]) for h in info.get("outputs", {}).get("heads", [])]
        head_columns(heads)
        settings = _settings(info, rec, camera, tactile, slop_ms)
        store: Store = (
            RecordingParquet(out, heads, settings) if out.suffix == ".parquet" else RecordingMcap(out, settings)
        )
        plan = await plan_for(client, str(info["name"]), concurrency, pairs_per_request)
        takes_sensor = bool(info.get("preprocess", {}).get("tactile_reference"))
        model = (settings["vitapes.model"], settings["vitapes.version"])
        options = Options(round(slop_ms * 1e6), limit, sensor if takes_sensor else None, with_inputs, model)
        run = _Run(client, rec, store, plan, options)
        start = time.perf_counter()
        try:
            await run.pump(progress)
        except asyncio.CancelledError:  # Ctrl-C: OUT gets what was computed, then the interrupt goes on
            store.merge()
            raise
        except BaseException:
            store.flush()  # kept beside OUT for the next run; OUT stays as it was
            raise
        seconds = time.perf_counter() - start
        rows = store.merge()
        tally = run.tally
        return RecordingSummary(
            out, rows, tally.computed, tally.read, rec.count(tactile), tally.before, dict(tally.skipped),
            tally.nearest_ms, slop_ms, seconds, plan, run.stopped,
        )  # fmt: skip


def _settings(info: Mapping[str, Any], rec: Recording, camera: str, tactile: str, slop_ms: float) -> dict[str, str]:
    """What OUT's answers depend on, written into every file and checked when resuming."""
    return {
        "vitapes.model": str(info["name"]),
        "vitapes.version": str(info["version"]),
        "vitapes.camera": camera,
        "vitapes.tactile": tactile,
        "vitapes.slop_ms": f"{slop_ms:g}",
        "vitapes.recording": f"starts {rec.start_ns} ns, {rec.count(tactile)} tactile frames",
    }


class _Run:
    def __init__(self, client: AsyncVitapesClient, rec: Recording, store: Store, plan: Plan, options: Options) -> None:
        self.client, self.rec, self.store, self.plan, self.options = client, rec, store, plan, options
        self.pairer: Pairer[Frame] = Pairer(options.slop_ns)
        self.queued = 0  # pairs sent, or about to be, in this run
        self.stopped = False  # at --limit
        self.tally = Tally()
        self.resume = store.last_stamp()
        topics = (rec.topic("camera"), rec.topic("tactile"))
        self.seen = dict.fromkeys(topics, 0)
        self.copied = {t: store.copied(t) for t in topics}

    async def pump(self, progress: bool) -> None:
        """Chunks out as they fill, `plan.concurrency` in flight; each answer in once those before it are."""
        bar = Progress(self.rec.count(self.rec.topic("tactile")), "tactile frames", progress, unit="frame")
        window: deque[tuple[list[Job], asyncio.Task[PredictResponse]]] = deque()
        try:
            async with contextlib.aclosing(self._chunks(bar)) as chunks:
                async for chunk in chunks:
                    if len(window) >= self.plan.concurrency:
                        await self._commit(*window.popleft())
                    window.append((chunk, asyncio.create_task(self._send(chunk))))
            while window:
                await self._commit(*window.popleft())
        finally:
            bar.close()
            for _, task in window:
                task.cancel()
            await asyncio.gather(*(task for _, task in window), return_exceptions=True)

    async def _chunks(self, bar: Progress) -> AsyncGenerator[list[Job], None]:
        size, chunk = self.plan.pairs_per_request, []
        if self.options.limit == 0:
            self.stopped = True
            return
        with contextlib.closing(self.rec.frames()) as frames:
            for frame in frames:
                chunk += self._decided(self._feed(frame, bar))
                while len(chunk) >= size:
                    yield chunk[:size]
                    chunk = chunk[size:]
                if self.stopped:
                    break
                await asyncio.sleep(0)  # the answers' I/O between two frames
            else:
                chunk += self._decided(self.pairer.finish())
        for start in range(0, len(chunk), size):
            yield chunk[start : start + size]

    def _feed(self, frame: Frame, bar: Progress) -> list[Paired[Frame] | Skipped]:
        check_image(frame.msgtype, frame.msg, frame.topic)  # every frame, paired or not
        if self.options.copy:
            self.seen[frame.topic] += 1
            if self.seen[frame.topic] > self.copied[frame.topic]:  # not copied by an earlier run
                self.store.add_input(frame)
        if frame.role == "camera":
            return self.pairer.camera(frame.stamp_ns, frame)
        bar.advance(1)
        self.tally.read += 1
        if self.resume is not None and frame.stamp_ns <= self.resume:
            self.tally.before += 1
            return []
        return self.pairer.tactile(frame.stamp_ns, frame)

    def _decided(self, decisions: list[Paired[Frame] | Skipped]) -> list[Job]:
        """The pairs among `decisions`, their images encoded; the skipped ones counted; none past --limit."""
        jobs = []
        for decision in decisions:
            if self.stopped:
                break
            if isinstance(decision, Skipped):
                self._skip(decision)
                continue
            camera, tactile = decision.camera, decision.tactile
            pair = Pair(
                encoded_image(camera.msgtype, camera.msg, camera.topic),
                encoded_image(tactile.msgtype, tactile.msg, tactile.topic),
                sensor=self.options.sensor,
            )
            jobs.append(Job(decision.stamp_ns, decision.camera_stamp_ns, pair))
            self.queued += 1
            self.stopped = self.options.limit is not None and self.queued >= self.options.limit
        return jobs

    def _skip(self, skipped: Skipped) -> None:
        self.tally.skipped[skipped.reason] += 1
        if skipped.nearest_ns is not None:
            ms = skipped.nearest_ns / 1e6
            low, high = self.tally.nearest_ms or (ms, ms)
            self.tally.nearest_ms = (min(low, ms), max(high, ms))

    async def _send(self, jobs: list[Job]) -> PredictResponse:
        pairs = [job.pair for job in jobs]
        return await retrying(
            lambda: self.client.predict_pairs(
                pairs, top_k=TOP_K, matches=MATCHES, include_embedding=True, timeout_ms=None
            )
        )

    async def _commit(self, jobs: list[Job], task: asyncio.Task[PredictResponse]) -> None:
        answer = await task
        model, want = (answer.model.name, answer.model.version), self.options.model
        if model != want:
            raise RecordingError(
                f"the server's model changed during the run, from {want[0]} {want[1]} to {model[0]} {model[1]}; "
                "the answers so far are kept beside --out: write the rest to another --out"
            )
        for job, result in zip(jobs, answer.results, strict=True):
            self.store.add_answer(Answer(job.stamp_ns, job.camera_stamp_ns, answer.model, result))
        self.tally.computed += len(jobs)
