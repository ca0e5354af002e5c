"""A small typed client of the ViTaPEs HTTP API (httpx), sync and async.

    from service.client import VitapesClient

    with VitapesClient("http://127.0.0.1:8000") as client:
        result = client.predict("examples/synth-glass/visual.jpg", "examples/synth-glass/tactile.png")
        print(result.results[0].predictions["category"][0], result.timing.total_ms)

Images are file paths or encoded bytes (JPEG, PNG, WebP, BMP); they are sent as base64 JSON, so
several pairs go in one request (computed together). An error answer of the server raises
`VitapesError` with its HTTP status, error code and message (`{"error": {"code", "message"}}`);
network failures raise httpx's own `httpx.TransportError`.

A control loop keeps one WebSocket open with `stream(frames)`: an iterator of `StreamAnswer`s, in
the order of the frames, each with its round trip (`latency_ms`); a frame the server dropped to
keep up (the newest is kept) says so (`dropped`, `reason`):

    with VitapesClient() as client:
        for answer in client.stream(camera_and_gelsight_frames(), priority="realtime"):
            ...
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import os
import sys
import threading
import time
from collections.abc import AsyncIterable, AsyncIterator, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Self, TypeVar
from urllib.parse import quote

import httpx
import numpy as np
import websockets.asyncio.client
import websockets.sync.client
from pydantic import BaseModel

from service.api.schemas import EmbedResponse, Health, PredictResponse, ReferencesAdded, ReferencesList
from vitapes_bundle.preprocess import InputSpec, load_rgb, preprocess_image

__all__ = [
    "AsyncVitapesClient",
    "Image",
    "Pair",
    "Reference",
    "StreamAnswer",
    "VitapesClient",
    "VitapesError",
    "kserve_body",
    "predict_body",
]

Image = bytes | str | os.PathLike[str]  # encoded image bytes, or the path of an image file
Response = TypeVar("Response", bound=BaseModel)
DEFAULT_URL = "http://127.0.0.1:8000"


class VitapesError(Exception):
    """The server answered with an error: `status` (HTTP), `code` (e.g. bad_image) and `message`."""

    def __init__(self, status: int, code: str, message: str, retry_after_s: float | None = None) -> None:
        super().__init__(f"{status} {code}: {message}")
        self.status, self.code, self.message, self.retry_after_s = status, code, message, retry_after_s


@dataclass(frozen=True)
class Pair:
    """One visual/tactile pair; `tactile_b` is the second tactile frame of a 6-channel bundle;
    `sensor` names the tactile sensor, for a model fed difference frames (GET /model: sensors)."""

    visual: Image
    tactile: Image
    tactile_b: Image | None = None
    sensor: str | None = None


@dataclass(frozen=True)
class Reference:
    """A labelled pair to register in the zero-shot gallery."""

    id: str
    label: str
    visual: Image
    tactile: Image
    tactile_b: Image | None = None
    sensor: str | None = None


def _b64(image: Image) -> str:
    data = image if isinstance(image, bytes) else Path(image).read_bytes()
    return base64.b64encode(data).decode("ascii")


def _pair_json(pair: Pair | Reference) -> dict[str, str]:
    item = {"visual": _b64(pair.visual), "tactile": _b64(pair.tactile)}
    if pair.tactile_b is not None:
        item["tactile_b"] = _b64(pair.tactile_b)
    if pair.sensor is not None:
        item["sensor"] = pair.sensor
    return item


def predict_body(pairs: Sequence[Pair], top_k: int = 3, matches: int = 5, include_embedding: bool = False) -> bytes:
    """The JSON body of POST /predict for `pairs` (encode once, send many times: load generators)."""
    return json.dumps(
        {
            "pairs": [_pair_json(p) for p in pairs],
            "top_k": top_k,
            "matches": matches,
            "include_embedding": include_embedding,
        }
    ).encode()


@dataclass(frozen=True)
class StreamAnswer:
    """The answer to one frame of a stream: `response` as /predict's, or `dropped` (with the
    server's `reason`), or `error`. `latency_ms`: from sending the frame to its answer."""

    id: int
    latency_ms: float
    response: PredictResponse | None = None
    dropped: bool = False
    reason: str | None = None
    error: VitapesError | None = None


Frame = Pair | Sequence[Pair]  # one stream message: a pair, or several computed together


def stream_message(
    frame_id: int, frame: Frame, top_k: int, matches: int, include_embedding: bool, priority: str | None
) -> str:
    """One /stream message: a /predict body with an `id` (and a `priority`, if given)."""
    pairs = [frame] if isinstance(frame, Pair) else list(frame)
    body: dict[str, Any] = json.loads(predict_body(pairs, top_k, matches, include_embedding))
    body["id"] = frame_id
    if priority is not None:
        body["priority"] = priority
    return json.dumps(body)


def _stream_answer(text: str | bytes, sent: dict[int, float]) -> StreamAnswer:
    data = json.loads(text)
    frame_id = data.get("id")
    started = sent.pop(frame_id, None) if isinstance(frame_id, int) else None
    latency = (time.perf_counter() - started) * 1000 if started is not None else float("nan")
    if data.get("dropped"):
        return StreamAnswer(frame_id, latency, dropped=True, reason=data.get("reason"))
    if "error" in data:
        error = VitapesError(0, data["error"]["code"], data["error"]["message"])
        return StreamAnswer(frame_id, latency, error=error)
    data.pop("id")
    return StreamAnswer(frame_id, latency, response=PredictResponse.model_validate(data))


def _stream_url(http: httpx.Client | httpx.AsyncClient, priority: str | None, timeout_ms: float | None) -> str:
    query = {k: v for k, v in (("priority", priority), ("timeout_ms", timeout_ms)) if v is not None}
    base = http.base_url
    url = base.copy_with(scheme="wss" if base.scheme == "https" else "ws").join("/stream")
    return str(url.copy_merge_params(http.params).copy_merge_params(query))  # the client's model too


def kserve_body(
    model_info: dict[str, Any], pairs: Sequence[Pair], sensor_frames: Mapping[str, Image] | None = None
) -> dict[str, Any]:
    """A KServe v2 infer request (JSON tensors) of `pairs`, preprocessed here as GET /model's `inputs`
    and `preprocess` say. A model fed difference frames needs each pair's sensor's no-contact frame
    in `sensor_frames` (the bundle's sensors/ folder holds its own), by name: the pair's `sensor`,
    else the training sensor's (`preprocess.tactile_reference.trained_on`)."""
    preprocess = model_info.get("preprocess", {})
    references: dict[str, np.ndarray] = {}  # each sensor's frame, decoded once for all pairs
    tensors: dict[str, list[Any]] = {}
    for pair in pairs:
        rows: dict[str, list[Any]] = {}  # per ONNX input, this pair's images in channel order
        for field in ("visual", "tactile", "tactile_b"):
            image, entry = getattr(pair, field), model_info["inputs"].get(field)
            if image is None or entry is None:
                continue
            spec = InputSpec(
                tuple(entry["size"]),
                tuple(entry["mean"]),
                tuple(entry["std"]),
                preprocess.get("decode", "full"),
                preprocess.get("resize", "cv2.INTER_AREA"),
            )
            if field == "tactile" and preprocess.get("tactile_reference"):
                name = pair.sensor or preprocess["tactile_reference"]["trained_on"]
                if name not in references:
                    references[name] = _sensor_frame(name, sensor_frames or {}, spec)
                spec = spec.with_reference(references[name])
            rows.setdefault(entry["onnx_name"], []).append(preprocess_image(_read(image), spec))
        for name, images in rows.items():  # a 6-channel `tactile` stacks tactile and tactile_b
            tensors.setdefault(name, []).append(np.concatenate(images, axis=0))
    return {
        "inputs": [
            {
                "name": name,
                "shape": [len(arrays), *arrays[0].shape],
                "datatype": "FP32",
                "data": [round(float(x), 6) for a in arrays for x in a.ravel()],
            }
            for name, arrays in tensors.items()
        ]
    }


def _read(image: Image) -> bytes:
    return image if isinstance(image, bytes) else Path(image).read_bytes()


def _sensor_frame(name: str, frames: Mapping[str, Image], spec: InputSpec) -> np.ndarray:
    if name not in frames:
        raise ValueError(
            f"this model subtracts each sensor's no-contact frame: pass sensor_frames={{{name!r}: "
            "image}} (client.sensor_frame(name) fetches it from the server)"
        )
    return load_rgb(_read(frames[name]), spec)


def _embed_body(pairs: Sequence[Pair]) -> bytes:
    return json.dumps({"pairs": [_pair_json(p) for p in pairs]}).encode()


def _references_body(items: Sequence[Reference]) -> bytes:
    return json.dumps({"items": [{"id": it.id, "label": it.label, **_pair_json(it)} for it in items]}).encode()


def _error(response: httpx.Response) -> VitapesError:
    """The server's error body, or (a proxy's or uvicorn's plain-text answer) the start of the text."""
    code, message = f"http_{response.status_code}", response.text[:300] or response.reason_phrase
    try:
        body = response.json()["error"]
        code, message = str(body["code"]), str(body["message"])
    except (ValueError, KeyError, TypeError):
        pass
    retry = response.headers.get("retry-after")
    return VitapesError(
        response.status_code, code, message, float(retry) if retry and retry.replace(".", "", 1).isdigit() else None
    )


def _checked(response: httpx.Response) -> httpx.Response:
    if response.is_error:
        raise _error(response)
    return response


def _parse(response: httpx.Response, model: type[Response]) -> Response:
    return model.model_validate_json(_checked(response).content)


def _headers(api_key: str | None, timeout_ms: float | None, json_body: bool = False) -> dict[str, str]:
    headers = {"content-type": "application/json"} if json_body else {}
    if api_key:
        headers["authorization"] = f"Bearer {api_key}"
    if timeout_ms is not None:
        headers["x-request-timeout-ms"] = f"{timeout_ms:g}"
    return headers


def _one(visual: Image, tactile: Image, tactile_b: Image | None, sensor: str | None) -> list[Pair]:
    return [Pair(visual, tactile, tactile_b, sensor)]


class VitapesClient:
    """Blocking client. `model`: the model every call names (a server may serve several: `models()`);
    left out, the server's default. `timeout_s` is httpx's per-request timeout; `timeout_ms` on a
    call asks the server for a shorter deadline (header X-Request-Timeout-Ms; past it: 504
    deadline_exceeded)."""

    def __init__(
        self,
        url: str = DEFAULT_URL,
        *,
        api_key: str | None = None,
        model: str | None = None,
        timeout_s: float = 60.0,
        http: httpx.Client | None = None,
    ) -> None:
        self.api_key = api_key
        self.http = http or httpx.Client(base_url=url, timeout=timeout_s)
        if model is not None:  # every call names it (`?model=`): the server's default otherwise
            self.http.params = self.http.params.merge({"model": model})

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def close(self) -> None:
        self.http.close()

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
            _one(visual, tactile, tactile_b, sensor),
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
        return self.predict_encoded(predict_body(pairs, top_k, matches, include_embedding), timeout_ms=timeout_ms)

    def predict_encoded(self, body: bytes, *, timeout_ms: float | None = None) -> PredictResponse:
        """POST /predict with a body made by `predict_body`."""
        r = self.http.post("/predict", content=body, headers=_headers(self.api_key, timeout_ms, json_body=True))
        return _parse(r, PredictResponse)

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
        sent: dict[int, float] = {}
        done = threading.Event()
        failure: list[BaseException] = []
        headers = _headers(self.api_key, None)
        url = _stream_url(self.http, priority, timeout_ms)
        with websockets.sync.client.connect(url, additional_headers=headers, max_size=None) as ws:

            def send_all() -> None:
                try:
                    for i, frame in enumerate(frames):
                        message = stream_message(i, frame, top_k, matches, include_embedding, None)
                        sent[i] = time.perf_counter()
                        ws.send(message)
                except BaseException as exc:  # handed to the reader, which raises it
                    failure.append(exc)
                finally:
                    done.set()

            sender = threading.Thread(target=send_all, name="vitapes-stream-sender", daemon=True)
            sender.start()
            while not (done.is_set() and not sent) and not failure:
                try:
                    text = ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                yield _stream_answer(text, sent)
            sender.join()
            if failure:
                raise failure[0]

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
        return self.embed_pairs(_one(visual, tactile, tactile_b, sensor), timeout_ms=timeout_ms)

    def embed_pairs(self, pairs: Sequence[Pair], *, timeout_ms: float | None = None) -> EmbedResponse:
        r = self.http.post(
            "/embed", content=_embed_body(pairs), headers=_headers(self.api_key, timeout_ms, json_body=True)
        )
        return _parse(r, EmbedResponse)

    def references(self) -> ReferencesList:
        """The zero-shot gallery: bundled and run-time references."""
        return _parse(self.http.get("/references", headers=_headers(self.api_key, None)), ReferencesList)

    def add_references(self, items: Sequence[Reference], *, timeout_ms: float | None = None) -> ReferencesAdded:
        """Register labelled pairs, all or none (409 reference_conflict for an id already there)."""
        r = self.http.post(
            "/references", content=_references_body(items), headers=_headers(self.api_key, timeout_ms, json_body=True)
        )
        return _parse(r, ReferencesAdded)

    def delete_reference(self, ref_id: str) -> None:
        _checked(self.http.delete(f"/references/{quote(ref_id)}", headers=_headers(self.api_key, None)))

    def live(self) -> Health:
        return _parse(self.http.get("/health/live", headers=_headers(self.api_key, None)), Health)

    def ready(self) -> Health:
        """200 once loaded and warmed up; raises VitapesError 503 not_ready before that and while draining."""
        return _parse(self.http.get("/health/ready", headers=_headers(self.api_key, None)), Health)

    def stats(self) -> dict[str, Any]:
        """Measured throughput, batch sizes, latency percentiles, engine (GET /stats)."""
        return dict(_checked(self.http.get("/stats", headers=_headers(self.api_key, None))).json())

    def model(self) -> dict[str, Any]:
        """The manifest's public part and the engine in use (GET /model)."""
        return dict(_checked(self.http.get("/model", headers=_headers(self.api_key, None))).json())

    def models(self) -> dict[str, Any]:
        """Every model the server offers or serves, with version, state, engine, memory (GET /models)."""
        return dict(_checked(self.http.get("/models", headers=_headers(self.api_key, None))).json())

    def load_model(self, name: str) -> dict[str, Any]:
        """Load or reload `name` from the server's repository (needs the API key if set); raises
        VitapesError 400 load_failed with the reason, the version served before still serving."""
        r = self.http.post(f"/v2/repository/models/{quote(name, safe='')}/load", headers=_headers(self.api_key, None))
        return dict(_checked(r).json())

    def unload_model(self, name: str) -> dict[str, Any]:
        r = self.http.post(f"/v2/repository/models/{quote(name, safe='')}/unload", headers=_headers(self.api_key, None))
        return dict(_checked(r).json())

    def sensor_frame(self, name: str) -> bytes:
        """A sensor's no-contact frame as the model subtracts it (PNG), for `kserve_body`'s sensor_frames."""
        return _checked(
            self.http.get(f"/model/sensors/{quote(name, safe='')}", headers=_headers(self.api_key, None))
        ).content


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
    ) -> None:
        self.api_key = api_key
        self.http = http or httpx.AsyncClient(base_url=url, timeout=timeout_s)
        if model is not None:  # every call names it (`?model=`): the server's default otherwise
            self.http.params = self.http.params.merge({"model": model})

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self.http.aclose()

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
            _one(visual, tactile, tactile_b, sensor),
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
        return await self.predict_encoded(predict_body(pairs, top_k, matches, include_embedding), timeout_ms=timeout_ms)

    async def predict_encoded(self, body: bytes, *, timeout_ms: float | None = None) -> PredictResponse:
        r = await self.http.post("/predict", content=body, headers=_headers(self.api_key, timeout_ms, json_body=True))
        return _parse(r, PredictResponse)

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
        sent: dict[int, float] = {}
        headers = _headers(self.api_key, None)
        url = _stream_url(self.http, priority, timeout_ms)
        async with websockets.asyncio.client.connect(url, additional_headers=headers, max_size=None) as ws:

            async def send_all() -> None:
                i = 0
                async for frame in _aiter(frames):
                    sent[i] = time.perf_counter()
                    await ws.send(stream_message(i, frame, top_k, matches, include_embedding, None))
                    i += 1

            sender = asyncio.create_task(send_all())
            try:
                while not (sender.done() and not sent):
                    receiver = asyncio.ensure_future(ws.recv())
                    await asyncio.wait({receiver, sender}, return_when=asyncio.FIRST_COMPLETED)
                    if not receiver.done():
                        receiver.cancel()
                        sender.result()  # the frames' iterator failed: raise it here
                        continue
                    yield _stream_answer(receiver.result(), sent)
                sender.result()
            finally:
                sender.cancel()

    async def embed(
        self,
        visual: Image,
        tactile: Image,
        *,
        tactile_b: Image | None = None,
        sensor: str | None = None,
        timeout_ms: float | None = None,
    ) -> EmbedResponse:
        return await self.embed_pairs(_one(visual, tactile, tactile_b, sensor), timeout_ms=timeout_ms)

    async def embed_pairs(self, pairs: Sequence[Pair], *, timeout_ms: float | None = None) -> EmbedResponse:
        r = await self.http.post(
            "/embed", content=_embed_body(pairs), headers=_headers(self.api_key, timeout_ms, json_body=True)
        )
        return _parse(r, EmbedResponse)

    async def references(self) -> ReferencesList:
        return _parse(await self.http.get("/references", headers=_headers(self.api_key, None)), ReferencesList)

    async def add_references(self, items: Sequence[Reference], *, timeout_ms: float | None = None) -> ReferencesAdded:
        r = await self.http.post(
            "/references", content=_references_body(items), headers=_headers(self.api_key, timeout_ms, json_body=True)
        )
        return _parse(r, ReferencesAdded)

    async def delete_reference(self, ref_id: str) -> None:
        _checked(await self.http.delete(f"/references/{quote(ref_id)}", headers=_headers(self.api_key, None)))

    async def live(self) -> Health:
        return _parse(await self.http.get("/health/live", headers=_headers(self.api_key, None)), Health)

    async def ready(self) -> Health:
        return _parse(await self.http.get("/health/ready", headers=_headers(self.api_key, None)), Health)

    async def stats(self) -> dict[str, Any]:
        return dict(_checked(await self.http.get("/stats", headers=_headers(self.api_key, None))).json())

    async def model(self) -> dict[str, Any]:
        return dict(_checked(await self.http.get("/model", headers=_headers(self.api_key, None))).json())

    async def models(self) -> dict[str, Any]:
        return dict(_checked(await self.http.get("/models", headers=_headers(self.api_key, None))).json())

    async def load_model(self, name: str) -> dict[str, Any]:
        path = f"/v2/repository/models/{quote(name, safe='')}/load"
        return dict(_checked(await self.http.post(path, headers=_headers(self.api_key, None))).json())

    async def unload_model(self, name: str) -> dict[str, Any]:
        path = f"/v2/repository/models/{quote(name, safe='')}/unload"
        return dict(_checked(await self.http.post(path, headers=_headers(self.api_key, None))).json())

    async def sensor_frame(self, name: str) -> bytes:
        return _checked(
            await self.http.get(f"/model/sensors/{quote(name, safe='')}", headers=_headers(self.api_key, None))
        ).content


async def _aiter(frames: AsyncIterable[Frame] | Iterable[Frame]) -> AsyncIterator[Frame]:
    if isinstance(frames, AsyncIterable):
        async for frame in frames:
            yield frame
    else:
        for frame in frames:
            yield frame


def _cli_sensor_frames(
    client: VitapesClient, info: dict[str, Any], sensor: str | None, frame: str | None
) -> dict[str, Image] | None:
    """The no-contact frame a model fed difference frames needs: the file given, else the server's."""
    reference = info.get("preprocess", {}).get("tactile_reference")
    if not reference:
        return None
    name = sensor or reference["trained_on"]
    return {name: frame if frame else client.sensor_frame(name)}


def main(argv: list[str] | None = None) -> int:
    """`python -m service.client kserve-body VISUAL TACTILE [--url URL]`: print a KServe v2 infer body."""
    p = argparse.ArgumentParser(prog="python -m service.client", description=main.__doc__)
    sub = p.add_subparsers(dest="verb", required=True)
    k = sub.add_parser("kserve-body", help="a KServe v2 infer request of one pair, preprocessed as /model says")
    k.add_argument("visual")
    k.add_argument("tactile")
    k.add_argument("--tactile-b", default=None, help="the second tactile image of a 6-channel bundle")
    k.add_argument("--url", default=DEFAULT_URL, help="the server whose /model gives the preprocessing")
    k.add_argument("--sensor", help="the tactile sensor's name, for a model fed difference frames")
    k.add_argument(
        "--sensor-frame",
        metavar="IMAGE",
        help="that sensor's no-contact frame (default: the server's, GET /model/sensors/NAME)",
    )
    args = p.parse_args(argv)
    with VitapesClient(args.url) as client:
        info = client.model()
        frames = _cli_sensor_frames(client, info, args.sensor, args.sensor_frame)
    json.dump(kserve_body(info, [Pair(args.visual, args.tactile, args.tactile_b, args.sensor)], frames), sys.stdout)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
