"""AsyncVitapesClient: the API's calls (service.client.calls) sent with an httpx.AsyncClient."""

from __future__ import annotations

import asyncio
import contextlib
import os
from collections.abc import AsyncIterable, AsyncIterator, Callable, Iterable, Sequence
from types import TracebackType
from typing import TYPE_CHECKING, Any, Self, TypeVar

import httpx

from service.client import calls, preparing
from service.client.bodies import one_pair
from service.client.calls import Call
from service.client.embed_dataset import EmbedSummary, embed_dataset
from service.client.stream import async_stream, stream_url
from service.client.values import DEFAULT_URL, Frame, Image, Pair, Reference, StreamAnswer, VitapesError
from service.protocol.answers import EmbedResponse, Health, PredictResponse, ReferencesAdded, ReferencesList

if TYPE_CHECKING:
    from service.client.recordings.run import RecordingSummary

T = TypeVar("T")


class AsyncVitapesClient:
    """The same calls as VitapesClient, awaitable (one httpx.AsyncClient, its connections pooled)."""

    def __init__(
        self,
        url: str = DEFAULT_URL,
        *,
        api_key: str | None = None,
        model: str | None = None,
        timeout_s: float = 60.0,
        http: httpx.AsyncClient | None = None,
        prepare: bool | None = None,
    ) -> None:
        self.api_key = api_key
        self.http = http or httpx.AsyncClient(base_url=url, timeout=timeout_s)
        calls.bind_model(self.http, model)
        self.prepare = preparing.wanted(prepare)  # service/client/preparing.py
        self._preparer: preparing.Preparer | None = None

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self.http.aclose()

    async def _send_pairs(self, pairs: Sequence[Pair], call: Callable[[Sequence[Pair], bool], Call[T]]) -> T:
        """VitapesClient._send_pairs, awaitable: the pairs are prepared in a thread, off the loop."""
        if not self.prepare:
            return await self._send(call(pairs, False))
        for again in (False, True):
            if self._preparer is None:
                self._preparer = preparing.Preparer.of(await self.model())
            ready = await asyncio.to_thread(self._preparer.pairs, pairs)
            if ready is None:
                return await self._send(call(pairs, False))
            try:
                return await self._send(call(ready, True))
            except VitapesError as exc:
                if preparing.unknown_to_server(exc):
                    self.prepare = False
                    return await self._send(call(pairs, False))
                if exc.code != preparing.NOT_PREPARED or again:
                    raise
                self._preparer = None  # another model version is served now: read /model again
        raise AssertionError("unreachable: the second try returns or raises")

    async def _send(self, call: Call[T]) -> T:
        return call.read(await self.http.send(call.request(self.http)))

    async def predict(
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
        return await self.predict_pairs(
            one_pair(visual, tactile, tactile_b, sensor),
            top_k=top_k,
            matches=matches,
            include_embedding=include_embedding,
            timeout_ms=timeout_ms,
        )

    async def predict_pairs(
        self,
        pairs: Sequence[Pair],
        *,
        top_k: int = 3,
        matches: int = 5,
        include_embedding: bool = False,
        timeout_ms: float | None = None,
    ) -> PredictResponse:
        return await self._send_pairs(
            pairs,
            lambda ready, prepared: calls.predict_pairs(
                self.api_key, ready, top_k, matches, include_embedding, timeout_ms, prepared
            ),
        )

    async def predict_encoded(self, body: bytes, *, timeout_ms: float | None = None) -> PredictResponse:
        return await self._send(calls.predict_encoded(self.api_key, body, timeout_ms))

    async def stream(
        self,
        frames: AsyncIterable[Frame] | Iterable[Frame],
        *,
        priority: str | None = None,
        timeout_ms: float | None = None,
        top_k: int = 3,
        matches: int = 5,
        include_embedding: bool = False,
    ) -> AsyncIterator[StreamAnswer]:
        """VitapesClient.stream, awaitable: `frames` may be an async iterable (a sensor's driver)."""
        url, headers = stream_url(self.http, priority, timeout_ms), calls.headers(self.api_key, None)
        answers = async_stream(url, headers, frames, top_k, matches, include_embedding)
        # Closed with this generator, not when collected: the WebSocket and the sender go at once.
        async with contextlib.aclosing(answers):
            async for answer in answers:
                yield answer

    async def embed(
        self,
        visual: Image,
        tactile: Image,
        *,
        tactile_b: Image | None = None,
        sensor: str | None = None,
        timeout_ms: float | None = None,
    ) -> EmbedResponse:
        return await self.embed_pairs(one_pair(visual, tactile, tactile_b, sensor), timeout_ms=timeout_ms)

    async def embed_pairs(self, pairs: Sequence[Pair], *, timeout_ms: float | None = None) -> EmbedResponse:
        return await self._send_pairs(
            pairs, lambda ready, prepared: calls.embed_pairs(self.api_key, ready, timeout_ms, prepared)
        )

    async def references(self) -> ReferencesList:
        return await self._send(calls.references(self.api_key))

    async def add_references(self, items: Sequence[Reference], *, timeout_ms: float | None = None) -> ReferencesAdded:
        return await self._send(calls.add_references(self.api_key, items, timeout_ms))

    async def delete_reference(self, ref_id: str) -> None:
        await self._send(calls.delete_reference(self.api_key, ref_id))

    async def live(self) -> Health:
        return await self._send(calls.health(self.api_key, "live"))

    async def ready(self) -> Health:
        return await self._send(calls.health(self.api_key, "ready"))

    async def stats(self) -> dict[str, Any]:
        return await self._send(calls.info(self.api_key, "/stats"))

    async def model(self) -> dict[str, Any]:
        return await self._send(calls.info(self.api_key, "/model"))

    async def models(self) -> dict[str, Any]:
        return await self._send(calls.info(self.api_key, "/models"))

    async def load_model(self, name: str) -> dict[str, Any]:
        return await self._send(calls.repository(self.api_key, name, "load"))

    async def unload_model(self, name: str) -> dict[str, Any]:
        return await self._send(calls.repository(self.api_key, name, "unload"))

    async def sensor_frame(self, name: str) -> bytes:
        return await self._send(calls.sensor_frame(self.api_key, name))

    async def embed_dataset(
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
        """VitapesClient.embed_dataset, awaitable."""
        return await embed_dataset(
            self,
            data,
            out,
            limit=limit,
            register=register,
            concurrency=concurrency,
            pairs_per_request=pairs_per_request,
            sensor=sensor,
            progress=progress,
        )

    async def predict_recording(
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
        """VitapesClient.predict_recording, awaitable."""
        from service.client.recordings.run import predict_recording  # rosbags and mcap: the recordings extra

        return await predict_recording(
            self,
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
        )
