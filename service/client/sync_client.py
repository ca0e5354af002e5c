"""VitapesClient: the API's calls (service.client.calls) sent with a blocking httpx.Client."""

from __future__ import annotations

import asyncio
import os
from collections.abc import Awaitable, Callable, Iterable, Iterator, Sequence
from typing import TYPE_CHECKING, Any, Self, TypeVar

import httpx

from service.client import calls, preparing
from service.client.async_client import AsyncVitapesClient
from service.client.bodies import one_pair
from service.client.calls import Call
from service.client.embed_dataset import EmbedSummary
from service.client.stream import blocking_stream, stream_url
from service.client.values import DEFAULT_URL, Frame, Image, Pair, Reference, StreamAnswer, VitapesError
from service.protocol.answers import EmbedResponse, Health, PredictResponse, ReferencesAdded, ReferencesList

if TYPE_CHECKING:
    from service.client.recordings.run import RecordingSummary

T = TypeVar("T")


class VitapesClient:
    """Blocking client. `model`: the model every call names (a server may serve several: `models()`);
    left out, the server's default. `timeout_s` is httpx's per-request timeout; `timeout_ms` on a
    call asks the server for a shorter deadline (header X-Request-Timeout-Ms; past it: 504
    deadline_exceeded). `prepare`: /predict's and /embed's images go decoded and resized as the
    served model declares, at its input size (service/client/preparing.py: the same answers, less
    work for the server); None, the default, prepares where OpenCV and vitapes_bundle can be imported
    (vitapes-serving, not the light vitapes-client)."""

    def __init__(
        self,
        url: str = DEFAULT_URL,
        *,
        api_key: str | None = None,
        model: str | None = None,
        timeout_s: float = 60.0,
        http: httpx.Client | None = None,
        prepare: bool | None = None,
    ) -> None:
        self.api_key = api_key
        self.http = http or httpx.Client(base_url=url, timeout=timeout_s)
        calls.bind_model(self.http, model)
        self.prepare = preparing.wanted(prepare)  # service/client/preparing.py
        self._preparer: preparing.Preparer | None = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def close(self) -> None:
        self.http.close()

    def _send(self, call: Call[T]) -> T:
        return call.read(self.http.send(call.request(self.http)))

    def _send_pairs(self, pairs: Sequence[Pair], call: Callable[[Sequence[Pair], bool], Call[T]]) -> T:
        """call(pairs, prepared) sent: with the pairs prepared for the served model where this
        client prepares (service/client/preparing.py), else as they are."""
        if not self.prepare:
            return self._send(call(pairs, False))
        for again in (False, True):
            if self._preparer is None:
                self._preparer = preparing.Preparer.of(self.model())
            ready = self._preparer.pairs(pairs)
            if ready is None:
                return self._send(call(pairs, False))
            try:
                return self._send(call(ready, True))
            except VitapesError as exc:
                if preparing.unknown_to_server(exc):
                    self.prepare = False
                    return self._send(call(pairs, False))
                if exc.code != preparing.NOT_PREPARED or again:
                    raise
                self._preparer = None  # another model version is served now: read /model again
        raise AssertionError("unreachable: the second try returns or raises")

    def predict(
        self,
        visual: Image,
        tactile: Image,
        *,
        tactile_b: Image | None = None,
        sensor: str | None = None,
        top_k: int = 3,
        matches: int = 5,
        include_embedding: bool = False,
        timeout_ms: float | None = None,
    ) -> PredictResponse:
        """Predictions, nearest references (and optionally the embedding) of one pair."""
        return self.predict_pairs(
            one_pair(visual, tactile, tactile_b, sensor),
            top_k=top_k,
            matches=matches,
            include_embedding=include_embedding,
            timeout_ms=timeout_ms,
        )

    def predict_pairs(
        self,
        pairs: Sequence[Pair],
        *,
        top_k: int = 3,
        matches: int = 5,
        include_embedding: bool = False,
        timeout_ms: float | None = None,
    ) -> PredictResponse:
        """Several pairs in one request (at most the server's VITAPES_MAX_PAIRS_PER_REQUEST)."""
        return self._send_pairs(
            pairs,
            lambda ready, prepared: calls.predict_pairs(
                self.api_key, ready, top_k, matches, include_embedding, timeout_ms, prepared
            ),
        )

    def predict_encoded(self, body: bytes, *, timeout_ms: float | None = None) -> PredictResponse:
        """POST /predict with a body made by `predict_body`."""
        return self._send(calls.predict_encoded(self.api_key, body, timeout_ms))

    def stream(
        self,
        frames: Iterable[Frame],
        *,
        priority: str | None = None,
        timeout_ms: float | None = None,
        top_k: int = 3,
        matches: int = 5,
        include_embedding: bool = False,
    ) -> Iterator[StreamAnswer]:
        """Each item of `frames` (a Pair, or several pairs computed together) goes out on one
        WebSocket /stream as `frames` yields it (give it at the sensors' rate); the answers come
        back in order. `priority="realtime"`: the batcher's lane for a control loop. `timeout_ms`:
        each frame's deadline from its arrival; a frame that would miss it is answered dropped."""
        url, headers = stream_url(self.http, priority, timeout_ms), calls.headers(self.api_key, None)
        yield from blocking_stream(url, headers, frames, top_k, matches, include_embedding)

    def embed(
        self,
        visual: Image,
        tactile: Image,
        *,
        tactile_b: Image | None = None,
        sensor: str | None = None,
        timeout_ms: float | None = None,
    ) -> EmbedResponse:
        """The L2-normalised embedding of one pair (`.embeddings[0]`)."""
        return self.embed_pairs(one_pair(visual, tactile, tactile_b, sensor), timeout_ms=timeout_ms)

    def embed_pairs(self, pairs: Sequence[Pair], *, timeout_ms: float | None = None) -> EmbedResponse:
        return self._send_pairs(
            pairs, lambda ready, prepared: calls.embed_pairs(self.api_key, ready, timeout_ms, prepared)
        )

    def references(self) -> ReferencesList:
        """The zero-shot gallery: bundled and run-time references."""
        return self._send(calls.references(self.api_key))

    def add_references(self, items: Sequence[Reference], *, timeout_ms: float | None = None) -> ReferencesAdded:
        """Register labelled pairs, all or none (409 reference_conflict for an id already there)."""
        return self._send(calls.add_references(self.api_key, items, timeout_ms))

    def delete_reference(self, ref_id: str) -> None:
        self._send(calls.delete_reference(self.api_key, ref_id))

    def live(self) -> Health:
        return self._send(calls.health(self.api_key, "live"))

    def ready(self) -> Health:
        """200 once loaded and warmed up; raises VitapesError 503 not_ready before that and while draining."""
        return self._send(calls.health(self.api_key, "ready"))

    def stats(self) -> dict[str, Any]:
        """Measured throughput, batch sizes, latency percentiles, engine (GET /stats)."""
        return self._send(calls.info(self.api_key, "/stats"))

    def model(self) -> dict[str, Any]:
        """The manifest's public part and the engine in use (GET /model)."""
        return self._send(calls.info(self.api_key, "/model"))

    def models(self) -> dict[str, Any]:
        """Every model the server offers or serves, with version, state, engine, memory (GET /models)."""
        return self._send(calls.info(self.api_key, "/models"))

    def load_model(self, name: str) -> dict[str, Any]:
        """Load or reload `name` from the server's repository (needs the API key if set); raises
        VitapesError 400 load_failed with the reason, the version served before still serving."""
        return self._send(calls.repository(self.api_key, name, "load"))

    def unload_model(self, name: str) -> dict[str, Any]:
        return self._send(calls.repository(self.api_key, name, "unload"))

    def sensor_frame(self, name: str) -> bytes:
        """A sensor's no-contact frame as the model subtracts it (PNG), for `kserve_body`'s sensor_frames."""
        return self._send(calls.sensor_frame(self.api_key, name))

    def embed_dataset(
        self,
        data: str | os.PathLike[str],
        out: str | os.PathLike[str],
        *,
        limit: int | None = None,
        register: bool = False,
        concurrency: int | None = None,
        pairs_per_request: int | None = None,
        sensor: str | None = None,
        progress: bool = False,
    ) -> EmbedSummary:
        """Embed every pair of the data set in `data` (Touch-and-Go layout) into the Parquet file
        `out` (id, embedding, category, category_score), going on from the rows `out` already
        holds; at most `limit` more pairs; `register`: the rows into the gallery too. Requests of
        the server's max batch size, two per engine worker in flight unless given
        (service.client.embed_dataset). Runs its own event loop: from async code, use
        AsyncVitapesClient.embed_dataset."""
        return _blocking(
            self,
            lambda client: client.embed_dataset(
                data,
                out,
                limit=limit,
                register=register,
                concurrency=concurrency,
                pairs_per_request=pairs_per_request,
                sensor=sensor,
                progress=progress,
            ),
        )

    def predict_recording(
        self,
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
        """Predict every tactile frame of `recording` (a ROS 1 .bag, a ROS 2 bag folder or an .mcap
        file) with the `camera` frame nearest by header stamp within `slop_ms`, into `out` (.parquet
        rows or .mcap topics; `with_inputs`: the two topics copied into the .mcap), going on after the
        last answer `out` holds; at most `limit` more pairs (service.client.recordings). Needs the
        recordings extra (rosbags, mcap, mcap-ros2-support, pyarrow). Runs its own event loop: from
        async code, use AsyncVitapesClient.predict_recording."""
        return _blocking(
            self,
            lambda client: client.predict_recording(
                recording,
                out,
                camera=camera,
                tactile=tactile,
                slop_ms=slop_ms,
                limit=limit,
                sensor=sensor,
                with_inputs=with_inputs,
                concurrency=concurrency,
                pairs_per_request=pairs_per_request,
                progress=progress,
            ),
        )


def _blocking(sync: VitapesClient, work: Callable[[AsyncVitapesClient], Awaitable[T]]) -> T:
    """`work` from blocking code, on an event loop of its own: a bulk run keeps many requests in
    flight, which takes an AsyncVitapesClient, here with this client's settings (its URL, `?model=`,
    timeout and `prepare`)."""
    http = sync.http

    async def run() -> T:
        mirror = httpx.AsyncClient(base_url=http.base_url, params=http.params, timeout=http.timeout)
        async with AsyncVitapesClient(api_key=sync.api_key, http=mirror, prepare=sync.prepare) as client:
            return await work(client)

    return asyncio.run(run())
