"""The robot loop through real server processes: the sensors' raw frames in KServe v2 (HTTP and
gRPC, UINT8 and BYTES) against /predict's answer for the same pixels; the WebSocket /stream and
gRPC ModelStreamInfer answering every frame in order; the realtime lane overtaking queued bulk
pairs, read from the batcher's state in /stats (not from timings); and a client that vanishes
mid-stream, whose queued frames leave the batcher."""

from __future__ import annotations

import base64
import json
import queue
import threading
from collections.abc import Callable, Iterator
from typing import Any

import cv2
import grpc
import httpx
import numpy as np
import pytest
from websockets.sync.client import connect

from service.client import Pair, VitapesClient, stream_message
from tests.helpers import ServerProcess, peer_ports, wait_for, wait_until

th = pytest.importorskip("tritonclient.http")
tg = pytest.importorskip("tritonclient.grpc")


@pytest.fixture(scope="module")
def png_pairs(pairs: list[tuple[bytes, bytes]]) -> list[tuple[bytes, bytes]]:
    """The pairs as lossless PNG files: decoded pixels are the same for every reader of the file."""

    def png(data: bytes) -> bytes:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        return bytes(cv2.imencode(".png", img)[1])

    return [(png(v), png(t)) for v, t in pairs]


def rgb(data: bytes) -> np.ndarray:
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def model_name(server: ServerProcess) -> str:
    return str(httpx.get(f"{server.url}/model").json()["name"])


def predicted(server: ServerProcess, pair: tuple[bytes, bytes], sensor: str | None = None) -> dict[str, Any]:
    with VitapesClient(server.url) as client:
        result = client.predict(*pair, sensor=sensor, include_embedding=True, top_k=20).results[0]
    return {
        "embedding": np.asarray(result.embedding),
        "category": {s.label: s.score for s in result.predictions["category"]},
    }


def softmax(logits: np.ndarray) -> np.ndarray:
    e = np.exp(logits - logits.max())
    return e / e.sum()


def raw_inputs(module: Any, pair: tuple[bytes, bytes], datatype: str) -> list[Any]:
    inputs = []
    for name, data in zip(("visual_raw", "tactile_raw"), pair, strict=True):
        arr = rgb(data)[None] if datatype == "UINT8" else np.array([data], dtype=np.object_)
        tensor = module.InferInput(name, list(arr.shape), datatype)
        tensor.set_data_from_numpy(arr)
        inputs.append(tensor)
    return inputs


@pytest.mark.parametrize("transport", ["http", "grpc"])
@pytest.mark.parametrize("datatype", ["UINT8", "BYTES"])
@pytest.mark.parametrize("sensor", [None, "gelsight_mini"])
def test_raw_frames_answer_as_predict(
    fp32_server: ServerProcess, png_pairs: list[tuple[bytes, bytes]], transport: str, datatype: str, sensor: str | None
) -> None:
    """For the same decoded pixels, v2's raw frames give /predict's embedding and scores within 1e-5."""
    module, target = (
        (th, fp32_server.url.removeprefix("http://")) if transport == "http" else (tg, fp32_server.grpc_target)
    )
    pair = png_pairs[1]
    client = module.InferenceServerClient(target)
    parameters = {"sensor": sensor} if sensor else None
    result = client.infer(model_name(fp32_server), raw_inputs(module, pair, datatype), parameters=parameters)
    want = predicted(fp32_server, pair, sensor)
    emb = result.as_numpy("embedding")[0]
    np.testing.assert_allclose(emb / np.linalg.norm(emb), want["embedding"], atol=1e-5)
    labels = httpx.get(f"{fp32_server.url}/model").json()["outputs"]["heads"][0]["labels"]
    scores = dict(zip(labels, softmax(result.as_numpy("category_logits")[0]), strict=True))
    for label, score in want["category"].items():
        assert abs(scores[label] - score) < 1e-5, label


def test_raw_frames_of_several_pairs_and_any_size_in_json(
    fp32_server: ServerProcess, png_pairs: list[tuple[bytes, bytes]]
) -> None:
    """Plain JSON v2: UINT8 `data` as integers, BYTES `data` as base64, frames of another size."""
    big = [
        cv2.imencode(".png", cv2.resize(cv2.imdecode(np.frombuffer(v, np.uint8), 1), (300, 260)))[1].tobytes()
        for v, _ in png_pairs[:2]
    ]
    frames = [rgb(b) for b in big]
    body = {
        "inputs": [
            {
                "name": "visual_raw",
                "datatype": "UINT8",
                "shape": [2, 260, 300, 3],
                "data": np.stack(frames).ravel().tolist(),
            },
            {
                "name": "tactile_raw",
                "datatype": "BYTES",
                "shape": [2],
                "data": [base64.b64encode(t).decode() for _, t in png_pairs[:2]],
            },
        ]
    }
    r = httpx.post(f"{fp32_server.url}/v2/models/{model_name(fp32_server)}/infer", json=body, timeout=30)
    assert r.status_code == 200, r.text
    emb = {o["name"]: np.asarray(o["data"]).reshape(o["shape"]) for o in r.json()["outputs"]}["embedding"]
    for row, (v, (_, t)) in zip(emb, zip(big, png_pairs[:2], strict=True), strict=True):
        np.testing.assert_allclose(row / np.linalg.norm(row), predicted(fp32_server, (v, t))["embedding"], atol=1e-5)


@pytest.mark.parametrize(
    ("inputs", "status", "says"),
    [
        ([("visual_raw", "UINT8", [1, 8, 8, 4]), ("tactile_raw", "UINT8", [1, 8, 8, 3])], 400, "[B, H, W, 3] RGB"),
        ([("visual_raw", "FP32", [1, 8, 8, 3]), ("tactile_raw", "UINT8", [1, 8, 8, 3])], 400, "raw frames are UINT8"),
        ([("visual_raw", "UINT8", [1, 8, 8, 3])], 400, "input 'tactile_raw' is missing"),
        ([("visual_raw", "UINT8", [1, 8, 8, 3]), ("tactile", "FP32", [1, 3, 224, 224])], 400, "not both"),
        ([("visual_raw", "UINT8", [1, 8000, 8000, 3]), ("tactile_raw", "UINT8", [1, 8, 8, 3])], 413, "pixels"),
        ([("visual_raw", "UINT8", [2, 8, 8, 3]), ("tactile_raw", "UINT8", [1, 8, 8, 3])], 400, "same batch size"),
        ([("visual_raw", "BYTES", [1]), ("tactile_raw", "BYTES", [1])], 400, "not an image"),
    ],
)
def test_bad_raw_frames_are_told_what_to_fix(
    fp32_server: ServerProcess, inputs: list[tuple[str, str, list[int]]], status: int, says: str
) -> None:
    body = {
        "inputs": [
            {
                "name": n,
                "datatype": d,
                "shape": s,
                "data": [base64.b64encode(b"junk").decode()] if d == "BYTES" else [1] * 192,
            }
            for n, d, s in inputs
        ]
    }
    r = httpx.post(f"{fp32_server.url}/v2/models/{model_name(fp32_server)}/infer", json=body, timeout=30)
    assert r.status_code == status, r.text
    assert says in r.json()["error"]  # v2's error body: the message itself
    # gRPC answers the same message with the status code HTTP's maps to
    client = tg.InferenceServerClient(fp32_server.grpc_target)
    grpc_inputs = []
    for n, d, s in inputs:
        t = tg.InferInput(n, s, d)
        if d == "BYTES":
            t.set_data_from_numpy(np.array([b"junk"] * s[0], dtype=np.object_))
        elif int(np.prod(s)) < 10**6:
            t.set_data_from_numpy(np.ones(s, np.uint8 if d == "UINT8" else np.float32))
        grpc_inputs.append(t)
    if any(int(np.prod(s)) >= 10**6 for _, d, s in inputs if d == "UINT8"):
        return  # a frame that large would not even be sent
    with pytest.raises(tg.InferenceServerException) as caught:
        client.infer(model_name(fp32_server), grpc_inputs)
    code = grpc.StatusCode.RESOURCE_EXHAUSTED if status == 413 else grpc.StatusCode.INVALID_ARGUMENT
    assert caught.value.status() == f"StatusCode.{code.name}"
    assert says in caught.value.message()


def test_a_websocket_stream_of_100_pairs_is_answered_in_order(
    fp32_server: ServerProcess, pairs: list[tuple[bytes, bytes]]
) -> None:
    """Sent as fast as the socket takes them: every frame is answered, in order; backpressure drops
    frames in between (the newest is kept, so the last is computed), never the order."""
    frames = [pairs[i % len(pairs)] for i in range(100)]
    with connect(f"ws://127.0.0.1:{fp32_server.port}/stream", max_size=None) as ws:
        for i, pair in enumerate(frames):
            ws.send(stream_message(i, Pair(*pair), 3, 1, False, None))
        answers = [json.loads(ws.recv(timeout=60)) for _ in frames]
        assert [a["id"] for a in answers] == list(range(100))
        computed = [a for a in answers if "results" in a]
        dropped = [a for a in answers if a.get("dropped")]
        assert len(computed) + len(dropped) == 100, [a for a in answers if "results" not in a and not a.get("dropped")]
        assert answers[0] in computed
        assert answers[-1] in computed
        assert all("newer frame" in a["reason"] for a in dropped)
        for a in computed[:3]:
            want = predicted(fp32_server, frames[a["id"]])["category"]
            top = a["results"][0]["predictions"]["category"][0]
            assert abs(want[top["label"]] - top["score"]) < 1e-5
        # one frame at a time (a loop that waits for each answer): nothing is dropped
        for i in range(5):
            ws.send(stream_message(i, Pair(*frames[i]), 3, 1, False, "realtime"))
            answer = json.loads(ws.recv(timeout=60))
            assert answer["id"] == i
            assert "results" in answer
        ws.send("{not json")
        assert json.loads(ws.recv(timeout=60))["error"]["code"] == "invalid_request"


def test_the_client_streams_and_grpc_streams_in_order(
    fp32_server: ServerProcess, png_pairs: list[tuple[bytes, bytes]]
) -> None:
    with VitapesClient(fp32_server.url) as client:
        answers = list(client.stream([Pair(*png_pairs[i % 3]) for i in range(12)], priority="realtime"))
    assert [a.id for a in answers] == list(range(12))
    assert answers[-1].response is not None
    assert all(a.dropped or a.response is not None for a in answers)

    results: queue.Queue[Any] = queue.Queue()
    client = tg.InferenceServerClient(fp32_server.grpc_target)
    client.start_stream(callback=lambda result, error: results.put((result, error)))
    try:
        for i in range(12):
            client.async_stream_infer(
                model_name(fp32_server), raw_inputs(tg, png_pairs[i % 3], "BYTES"), request_id=str(i)
            )
        got = [results.get(timeout=60) for _ in range(12)]
    finally:
        client.stop_stream()
    assert all(error is None for _, error in got), got
    responses = [result.get_response() for result, _ in got]
    assert [r.id for r in responses] == [str(i) for i in range(12)]
    assert not responses[-1].parameters.get("dropped")
    want = predicted(fp32_server, png_pairs[11 % 3])["embedding"]
    emb = got[-1][0].as_numpy("embedding")[0]
    np.testing.assert_allclose(emb / np.linalg.norm(emb), want, atol=1e-5)


def test_grpc_health_service_says_serving(fp32_server: ServerProcess) -> None:
    from service.api.proto import kserve_v2_pb2 as pb

    with grpc.insecure_channel(fp32_server.grpc_target) as channel:
        check = channel.unary_unary(
            "/grpc.health.v1.Health/Check",
            request_serializer=pb.HealthCheckRequest.SerializeToString,
            response_deserializer=pb.HealthCheckResponse.FromString,
        )
        assert check(pb.HealthCheckRequest(), timeout=10).status == pb.HealthCheckResponse.SERVING
        assert check(pb.HealthCheckRequest(service="nope"), timeout=10).status == pb.HealthCheckResponse.SERVICE_UNKNOWN


@pytest.fixture
def busy_server(start_server: Callable[..., ServerProcess]) -> ServerProcess:
    """fp32 (the slowest engine here) at batch 8: a bulk request of 8 pairs holds the engine long."""
    return start_server(
        VITAPES_RUNTIME="onnxruntime",
        VITAPES_PRECISION="fp32",
        VITAPES_MAX_BATCH_SIZE="8",
        VITAPES_MAX_QUEUE_PAIRS="32",
        VITAPES_MAX_DELAY_MS="0",
    )


def lanes(server: ServerProcess) -> dict[str, Any]:
    return dict(httpx.get(f"{server.url}/stats", timeout=10).json()["batcher"])


@pytest.fixture
def bulk_load(busy_server: ServerProcess, pairs: list[tuple[bytes, bytes]]) -> Iterator[dict[str, int]]:
    """Four clients sending 8-pair /predict requests back to back until the test ends."""
    from service.client import predict_body

    body = predict_body([Pair(*pairs[i % len(pairs)]) for i in range(8)], matches=0)
    stop = threading.Event()
    codes: dict[str, int] = {}

    def client() -> None:
        with httpx.Client(base_url=busy_server.url, timeout=60) as http:
            while not stop.is_set():
                status = http.post("/predict", content=body, headers={"content-type": "application/json"}).status_code
                codes[str(status)] = codes.get(str(status), 0) + 1

    threads = [threading.Thread(target=client, daemon=True) for _ in range(4)]
    for t in threads:
        t.start()
    yield codes
    stop.set()
    for t in threads:
        t.join(60)


def test_the_realtime_lane_overtakes_queued_bulk_pairs(
    busy_server: ServerProcess, bulk_load: dict[str, int], png_pairs: list[tuple[bytes, bytes]]
) -> None:
    assert wait_for(lambda: lanes(busy_server)["lanes"]["bulk"]["queued_pairs"] >= 16, 60), lanes(busy_server)
    with VitapesClient(busy_server.url) as client:
        r = client.http.post(
            "/predict",
            content=json.dumps(
                {
                    "pairs": [
                        {
                            "visual": base64.b64encode(png_pairs[0][0]).decode(),
                            "tactile": base64.b64encode(png_pairs[0][1]).decode(),
                        }
                    ]
                }
            ),
            headers={"content-type": "application/json", "x-priority": "realtime"},
        )
    assert r.status_code == 200, r.text
    state = lanes(busy_server)
    assert state["realtime_requests"] == 1
    assert state["overtaken_pairs"] >= 8  # at least one queued 8-pair request went after it
    bad = httpx.post(f"{busy_server.url}/predict", json={"pairs": []}, headers={"x-priority": "urgent"})
    assert bad.status_code == 422
    assert "X-Priority" in bad.json()["error"]["message"]


def test_a_client_that_vanishes_mid_stream_frees_its_queued_work(
    busy_server: ServerProcess, bulk_load: dict[str, int], pairs: list[tuple[bytes, bytes]]
) -> None:
    """Its frames queue behind the bulk requests (the bulk lane); it goes away; they leave the queue."""
    assert wait_for(lambda: lanes(busy_server)["lanes"]["bulk"]["queued_requests"] >= 2, 60), lanes(busy_server)
    before = httpx.get(f"{busy_server.url}/stats").json()["engine"]["cancelled_requests"]
    with connect(f"ws://127.0.0.1:{busy_server.port}/stream?priority=bulk", max_size=None) as ws:
        for i in range(2):
            ws.send(stream_message(i, Pair(*pairs[i]), 3, 1, False, None))
        # The bulk requests hold 8 pairs each, the frames 1: the frames are queued when the count is not a
        # multiple of 8.
        assert wait_for(lambda: lanes(busy_server)["lanes"]["bulk"]["queued_pairs"] % 8 == 2, 30), lanes(busy_server)
        port = ws.socket.getsockname()[1]
        ws.socket.close()  # vanishes: no close frame
    assert wait_for(
        lambda: httpx.get(f"{busy_server.url}/stats").json()["engine"]["cancelled_requests"] >= before + 1, 30
    ), httpx.get(f"{busy_server.url}/stats").json()["engine"]
    assert httpx.get(f"{busy_server.url}/health/ready").status_code == 200
    # The server is done with the stream: its connection closed, none of its frames left in the queue.
    wait_until(
        lambda: (
            port not in peer_ports(busy_server.proc.pid, busy_server.port)
            and lanes(busy_server)["lanes"]["bulk"]["queued_pairs"] % 8 == 0
        ),
        timeout=30,
        what="the server to close the vanished stream and withdraw its frames",
    )
    assert "Traceback" not in busy_server.log()


def test_the_control_loop_example_prints_its_percentiles(fp32_server: ServerProcess) -> None:
    import subprocess
    import sys

    from tests.helpers import ROOT

    out = subprocess.run(
        [sys.executable, "examples/control_loop.py", "--url", fp32_server.url, "--rate", "5", "--seconds", "2"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout
    last = out.strip().splitlines()[-1]
    assert last.startswith("all: 10 frames:"), out
    assert "round trip p50" in last
    assert "0 failed" in last
