"""KServe v2 over gRPC through a real server process (the fp32 reference engine, so answers compare
within 1e-4): tritonclient.grpc's health, metadata and infer (raw and typed tensor contents)
against /predict's answer for the same pixels, and bad input answered with INVALID_ARGUMENT /
RESOURCE_EXHAUSTED / NOT_FOUND and a message, never INTERNAL."""

from __future__ import annotations

import json
import socket
from collections.abc import Callable
from pathlib import Path

import grpc
import numpy as np
import pytest

from service.client import VitapesClient
from tests.helpers import ServerProcess, free_port, independent_preprocess, trained_frame, wait_until

tc = pytest.importorskip("tritonclient.grpc")
from tritonclient.grpc import service_pb2, service_pb2_grpc  # noqa: E402 - after the skip


def _feeds(shipped_bundle: Path, pair: tuple[bytes, bytes]) -> dict[str, np.ndarray]:
    manifest = json.loads((shipped_bundle / "manifest.json").read_text())
    v, t = pair
    return {
        "visual": independent_preprocess(v, manifest["inputs"]["visual"], manifest["preprocess"]),
        "tactile": independent_preprocess(
            t, manifest["inputs"]["tactile"], manifest["preprocess"], trained_frame(shipped_bundle, manifest)
        ),
    }


def _inputs(feeds: dict[str, np.ndarray]) -> list:  # type: ignore[type-arg]
    inputs = []
    for key, arr in feeds.items():
        inp = tc.InferInput(key, list(arr.shape), "FP32")
        inp.set_data_from_numpy(arr)  # raw_input_contents
        inputs.append(inp)
    return inputs


@pytest.fixture(scope="module")
def name(shipped_bundle: Path) -> str:
    return str(json.loads((shipped_bundle / "manifest.json").read_text())["name"])


def test_health_and_metadata(fp32_server: ServerProcess, name: str) -> None:
    client = tc.InferenceServerClient(fp32_server.grpc_target)
    assert client.is_server_live()
    assert client.is_server_ready()
    assert client.is_model_ready(name)
    assert client.get_server_metadata().name == "vitapes"
    meta = client.get_model_metadata(name)
    assert [i.name for i in meta.inputs] == ["visual", "tactile"]
    assert list(meta.inputs[0].shape) == [-1, 3, 224, 224]
    assert "embedding" in [o.name for o in meta.outputs]
    with pytest.raises(tc.InferenceServerException, match="no model named"):
        client.is_model_ready("nope")


def test_raw_infer_answers_as_predict(
    fp32_server: ServerProcess, shipped_bundle: Path, pairs: list[tuple[bytes, bytes]], name: str
) -> None:
    feeds = _feeds(shipped_bundle, pairs[0])
    client = tc.InferenceServerClient(fp32_server.grpc_target)
    result = client.infer(name, _inputs(feeds), request_id="robot-7", headers={"x-request-id": "grpc-call-7"})
    assert result.get_response().id == "robot-7"

    def access() -> list[str]:
        return [line for line in fp32_server.log().splitlines() if "[grpc-call-7]" in line and "vitapes.access" in line]

    wait_until(access, timeout=30, what="the access-log line of gRPC call grpc-call-7")
    assert len(access()) == 1, access()
    assert "GRPC ModelInfer 200 model=" in access()[0]
    emb = result.as_numpy("embedding")[0]
    with VitapesClient(fp32_server.url) as ours:
        pred = ours.predict(*pairs[0], include_embedding=True).results[0]
    np.testing.assert_allclose(emb / np.linalg.norm(emb), pred.embedding or [], atol=1e-4)
    assert result.as_numpy("category_logits").shape == (1, 20)


def test_typed_contents_answer_as_raw(
    fp32_server: ServerProcess, shipped_bundle: Path, pairs: list[tuple[bytes, bytes]], name: str
) -> None:
    """Typed `contents.fp32_contents`, built from tritonclient's own messages, against raw contents."""
    feeds = {k: np.concatenate([v, v]) for k, v in _feeds(shipped_bundle, pairs[1]).items()}  # a batch of 2
    request = service_pb2.ModelInferRequest(model_name=name)
    for key, arr in feeds.items():
        tensor = request.inputs.add(name=key, datatype="FP32", shape=list(arr.shape))
        tensor.contents.fp32_contents.extend(arr.ravel().tolist())
    request.outputs.add(name="embedding")
    with grpc.insecure_channel(
        fp32_server.grpc_target, options=[("grpc.max_send_message_length", 64 * 1024 * 1024)]
    ) as channel:
        typed = service_pb2_grpc.GRPCInferenceServiceStub(channel).ModelInfer(request, timeout=60)
    assert [o.name for o in typed.outputs] == ["embedding"]
    emb = np.frombuffer(typed.raw_output_contents[0], dtype="<f4").reshape(list(typed.outputs[0].shape))
    raw = tc.InferenceServerClient(fp32_server.grpc_target).infer(name, _inputs(feeds)).as_numpy("embedding")
    np.testing.assert_allclose(emb, raw, atol=1e-4)


@pytest.mark.parametrize(
    ("change", "code", "says"),
    [
        ("shape", grpc.StatusCode.INVALID_ARGUMENT, "has shape"),
        ("nan", grpc.StatusCode.INVALID_ARGUMENT, "NaN"),
        ("model", grpc.StatusCode.NOT_FOUND, "no model named"),
        ("output", grpc.StatusCode.INVALID_ARGUMENT, "unknown output"),
        ("too many", grpc.StatusCode.RESOURCE_EXHAUSTED, "the limit is"),
        ("datatype", grpc.StatusCode.INVALID_ARGUMENT, "accepted are FP32, UINT8 and BYTES"),
    ],
)
def test_bad_input_is_answered_with_a_code_and_a_message(
    fp32_server: ServerProcess,
    shipped_bundle: Path,
    pairs: list[tuple[bytes, bytes]],
    name: str,
    change: str,
    code: grpc.StatusCode,
    says: str,
) -> None:
    feeds = _feeds(shipped_bundle, pairs[0])
    model, outputs = name, None
    if change == "shape":
        feeds["visual"] = feeds["visual"][:, :, :100]
    elif change == "nan":
        feeds["visual"] = feeds["visual"].copy()
        feeds["visual"][0, 0, 0, 0] = np.nan
    elif change == "model":
        model = "nope"
    elif change == "output":
        outputs = [tc.InferRequestedOutput("nope")]
    elif change == "too many":
        feeds = {k: np.repeat(v, 9, axis=0) for k, v in feeds.items()}  # the limit is 8
    inputs = _inputs(feeds)
    if change == "datatype":
        inputs = []
        for key, arr in feeds.items():
            inp = tc.InferInput(key, list(arr.shape), "FP64")
            inp.set_data_from_numpy(arr.astype(np.float64))
            inputs.append(inp)
    client = tc.InferenceServerClient(fp32_server.grpc_target)
    with pytest.raises(tc.InferenceServerException) as caught:
        client.infer(model, inputs, outputs=outputs)
    assert caught.value.status() == f"StatusCode.{code.name}", caught.value
    assert says in caught.value.message()
    assert client.is_server_ready()  # and it keeps serving
    assert "Traceback" not in fp32_server.log()  # a client's mistake is no failure of the server's


@pytest.mark.parametrize("kind", ["string_param", "int64_param"])
def test_a_bad_priority_is_invalid_argument_not_internal(
    fp32_server: ServerProcess, shipped_bundle: Path, pairs: list[tuple[bytes, bytes]], name: str, kind: str
) -> None:
    """`priority` "urgent" as a string and 5 as an int64 (tritonclient reserves the parameter's
    name, so the message is built by hand): the client's mistake, with a message, and no traceback
    in the server's log."""
    request = service_pb2.ModelInferRequest(model_name=name)
    for key, arr in _feeds(shipped_bundle, pairs[0]).items():
        request.inputs.add(name=key, datatype="FP32", shape=list(arr.shape))
        request.raw_input_contents.append(arr.astype("<f4").tobytes())
    setattr(request.parameters["priority"], kind, "urgent" if kind == "string_param" else 5)
    with grpc.insecure_channel(fp32_server.grpc_target) as channel, pytest.raises(grpc.RpcError) as caught:
        service_pb2_grpc.GRPCInferenceServiceStub(channel).ModelInfer(request, timeout=60)
    assert caught.value.code() == grpc.StatusCode.INVALID_ARGUMENT, caught.value
    assert "parameters.priority: must be one of realtime, bulk" in str(caught.value.details())
    assert "Traceback" not in fp32_server.log()
    assert tc.InferenceServerClient(fp32_server.grpc_target).is_server_ready()  # and it keeps serving


def test_a_grpc_port_in_use_stops_the_start(start_server: Callable[..., ServerProcess]) -> None:
    """Not a second server sharing the port unseen: the port is held by a socket that allows
    SO_REUSEPORT (as another gRPC server's does by default), and ours still refuses to start."""
    with socket.socket() as held:
        held.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        with pytest.raises(RuntimeError, match=f"cannot listen for gRPC on 127.0.0.1:{port}"):
            start_server(VITAPES_GRPC_PORT=str(port))


def test_with_key_scope_all_inference_needs_the_key(
    start_server: Callable[..., ServerProcess], shipped_bundle: Path, pairs: list[tuple[bytes, bytes]], name: str
) -> None:
    key = "grpc-test-key-0123456789"
    server = start_server(VITAPES_API_KEY=key, VITAPES_API_KEY_SCOPE="all", VITAPES_GRPC_PORT=str(free_port()))
    client = tc.InferenceServerClient(server.grpc_target)
    assert client.is_server_live()  # the probes stay open, as over HTTP
    assert client.is_server_ready()
    inputs = _inputs(_feeds(shipped_bundle, pairs[0]))
    with pytest.raises(tc.InferenceServerException) as missing:
        client.infer(name, inputs)
    assert missing.value.status() == "StatusCode.UNAUTHENTICATED"
    with pytest.raises(tc.InferenceServerException) as wrong:
        client.infer(name, inputs, headers={"authorization": "Bearer nope"})
    assert wrong.value.status() == "StatusCode.PERMISSION_DENIED"
    answer = client.infer(name, inputs, headers={"authorization": f"Bearer {key}"})
    assert answer.as_numpy("embedding").shape == (1, 384)
