"""A real uvicorn process on 127.0.0.1 with the shipped bundle, over real HTTP, with real image files."""

from __future__ import annotations

import base64
import json
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import onnxruntime as ort
import pytest

from service.client import Pair, Reference, VitapesClient, VitapesError
from tests.helpers import ROOT, ServerProcess, independent_preprocess, trained_frame, wait_until


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


def test_predict_json_and_multipart_with_real_files(
    shared_server: ServerProcess, pairs: list[tuple[bytes, bytes]]
) -> None:
    with VitapesClient(shared_server.url) as client:
        results = client.predict_pairs([Pair(v, t) for v, t in pairs], matches=3).results
    assert len(results) == 3
    assert all(len(x.matches) == 3 for x in results)
    v, t = pairs[1]
    files = {"visual": ("v.jpg", v, "image/jpeg"), "tactile": ("gelsight.png", t, "image/png")}
    m = httpx.post(f"{shared_server.url}/predict", files=files, timeout=60)  # multipart: the client sends JSON
    assert m.status_code == 200, m.text
    # The same pair alone (batch 1) and among three (batch 3): the same labels in the same order; the
    # scores agree to the engine's batch-size numerics (int8/bf16 kernels differ per shape). ONNX
    # Runtime's dynamic int8 file quantises each call's activations with one scale for the whole batch,
    # so there a pair's scores move with its neighbours (the default's card, Precisions): 7.6e-3 for
    # this pair, whose top two categories are close (1.2.0, on an AVX2 Zen 3).
    alone, among = m.json()["results"][0]["predictions"], results[1].predictions
    served_file = httpx.get(f"{shared_server.url}/model").json()["engine"]["model_file"]
    atol = 2e-2 if served_file.endswith(".ort-dynamic.onnx") else 2e-3
    for head, ranked in among.items():
        assert [p["label"] for p in alone[head]] == [p.label for p in ranked], head
        np.testing.assert_allclose([p["score"] for p in alone[head]], [p.score for p in ranked], atol=atol)


def test_stats_count_each_stages_cpu_time(shared_server: ServerProcess, pairs: list[tuple[bytes, bytes]]) -> None:
    """/stats' cpu_ms (bench.saturation divides it by the pairs served): every stage of a /predict
    request adds its own thread's CPU time, and a request refused for a bad image none to postprocess."""
    before = httpx.get(f"{shared_server.url}/stats").json()["cpu_ms"]
    with VitapesClient(shared_server.url, prepare=False) as client:  # full frames: the server resizes
        client.predict_pairs([Pair(v, t) for v, t in pairs], matches=3)
    after = httpx.get(f"{shared_server.url}/stats").json()["cpu_ms"]
    assert set(after) == {"parse", "decode", "resize", "normalise", "postprocess"}
    grew = {stage for stage in after if after[stage] > before[stage]}
    assert grew == set(after), f"stages that counted nothing: {set(after) - grew}"
    v, _ = pairs[0]
    bad = httpx.post(f"{shared_server.url}/predict", json={"pairs": [{"visual": b64(v), "tactile": b64(b"x" * 64)}]})
    assert bad.status_code == 400, bad.text
    last = httpx.get(f"{shared_server.url}/stats").json()["cpu_ms"]
    assert last["postprocess"] == after["postprocess"]  # refused at its decode: never computed


def test_default_engine_agrees_with_onnxruntime_run_independently(
    shared_server: ServerProcess, shipped_bundle: Path, pairs: list[tuple[bytes, bytes]]
) -> None:
    """Whatever auto serves, a client with only the manifest and model.onnx gets the same top-1 labels
    and embeddings within the manifest's accuracy gate."""
    manifest = json.loads((shipped_bundle / "manifest.json").read_text())
    client = VitapesClient(shared_server.url)
    engine = client.model()["engine"]
    assert engine["verified"] is True
    session = ort.InferenceSession(str(shipped_bundle / "model.onnx"), providers=["CPUExecutionProvider"])
    for v, t in pairs:
        feeds = {
            "visual": independent_preprocess(v, manifest["inputs"]["visual"], manifest["preprocess"]),
            "tactile": independent_preprocess(
                t, manifest["inputs"]["tactile"], manifest["preprocess"], trained_frame(shipped_bundle, manifest)
            ),
        }
        ref = dict(
            zip(["embedding", "category_logits"], session.run(["embedding", "category_logits"], feeds), strict=True)
        )
        got = client.predict(v, t, include_embedding=True).results[0]
        emb = ref["embedding"][0] / np.linalg.norm(ref["embedding"][0])
        assert float(np.dot(got.embedding or [], emb)) >= 0.99, engine
        labels = manifest["outputs"]["heads"][0]["labels"]
        assert got.predictions["category"][0].label == labels[int(ref["category_logits"][0].argmax())]
    client.close()


def test_service_equals_onnxruntime_run_independently(
    fp32_server: ServerProcess, shipped_bundle: Path, pairs: list[tuple[bytes, bytes]]
) -> None:
    shared_server = fp32_server  # the 1e-4 parity holds for the fp32 reference engine
    manifest = json.loads((shipped_bundle / "manifest.json").read_text())
    session = ort.InferenceSession(str(shipped_bundle / "model.onnx"), providers=["CPUExecutionProvider"])
    names = ["embedding", *(h["onnx_name"] for h in manifest["outputs"]["heads"])]
    client = VitapesClient(shared_server.url)
    for v, t in pairs:
        feeds = {
            "visual": independent_preprocess(v, manifest["inputs"]["visual"], manifest["preprocess"]),
            "tactile": independent_preprocess(
                t, manifest["inputs"]["tactile"], manifest["preprocess"], trained_frame(shipped_bundle, manifest)
            ),
        }
        ref = dict(zip(names, session.run(names, feeds), strict=True))
        got = client.predict(v, t, top_k=100, include_embedding=True).results[0]
        emb = ref["embedding"][0] / np.linalg.norm(ref["embedding"][0])
        np.testing.assert_allclose(got.embedding or [], emb, atol=1e-4)
        for head in manifest["outputs"]["heads"]:
            probs = softmax(ref[head["onnx_name"]][0])
            served = {p.label: p.score for p in got.predictions[head["name"]]}
            np.testing.assert_allclose([served[lab] for lab in head["labels"]], probs, atol=1e-4)
        # and the raw logits through KServe v2 with the same preprocessed tensors
        infer = {
            "inputs": [
                {"name": k, "shape": list(a.shape), "datatype": "FP32", "data": a.ravel().tolist()}
                for k, a in feeds.items()
            ]
        }
        out = httpx.post(f"{shared_server.url}/v2/models/{manifest['name']}/infer", json=infer, timeout=60).json()
        by_name = {o["name"]: np.array(o["data"]).reshape(o["shape"]) for o in out["outputs"]}
        for name in names:
            np.testing.assert_allclose(by_name[name], ref[name], atol=1e-4)
    client.close()


def test_tritonclient_matches_predict(
    fp32_server: ServerProcess, shipped_bundle: Path, pairs: list[tuple[bytes, bytes]]
) -> None:
    """The same tensors through KServe v2 and the pair through /predict: equal within 1e-4 on the
    fp32 reference engine (an int8 engine quantising activations per call moves them by more)."""
    import tritonclient.http as tc

    shared_server = fp32_server
    manifest = json.loads((shipped_bundle / "manifest.json").read_text())
    name = manifest["name"]
    client = tc.InferenceServerClient(url=shared_server.url.removeprefix("http://"))
    assert client.is_server_live()
    assert client.is_server_ready()
    assert client.is_model_ready(name)
    meta = client.get_model_metadata(name)
    assert [i["name"] for i in meta["inputs"]] == ["visual", "tactile"]
    runtime = httpx.get(f"{shared_server.url}/model").json()["engine"]["runtime"]
    assert meta["platform"] == {"onnxruntime": "onnxruntime_onnx", "openvino": "openvino"}[runtime]
    v, t = pairs[0]
    feeds = {
        "visual": independent_preprocess(v, manifest["inputs"]["visual"], manifest["preprocess"]),
        "tactile": independent_preprocess(
            t, manifest["inputs"]["tactile"], manifest["preprocess"], trained_frame(shipped_bundle, manifest)
        ),
    }
    inputs = []
    for key, arr in feeds.items():
        inp = tc.InferInput(key, list(arr.shape), "FP32")
        inp.set_data_from_numpy(arr, binary_data=True)
        inputs.append(inp)
    outputs = [
        tc.InferRequestedOutput("embedding", binary_data=True),
        tc.InferRequestedOutput("category_logits", binary_data=False),
    ]
    result = client.infer(name, inputs, outputs=outputs)
    emb = result.as_numpy("embedding")[0]
    logits = result.as_numpy("category_logits")[0]
    with VitapesClient(shared_server.url) as ours:
        pred = ours.predict(v, t, top_k=20, include_embedding=True).results[0]
    np.testing.assert_allclose(emb / np.linalg.norm(emb), pred.embedding or [], atol=1e-4)
    served = {p.label: p.score for p in pred.predictions["category"]}
    labels = manifest["outputs"]["heads"][0]["labels"]
    np.testing.assert_allclose(softmax(logits), [served[lab] for lab in labels], atol=1e-4)


def _post_many(url: str, body: dict, n: int) -> list[int]:  # type: ignore[type-arg]
    with ThreadPoolExecutor(n) as pool:
        futures = [pool.submit(httpx.post, f"{url}/predict", json=body, timeout=120) for _ in range(n)]
        return [f.result().status_code for f in futures]


def _raw_request_then_hang_up(port: int, body: bytes, until: Callable[[], object]) -> None:
    """Send a /predict request, wait with `until`, then close the connection without reading."""
    with socket.create_connection(("127.0.0.1", port)) as s:
        s.sendall(
            b"POST /predict HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            + f"Content-Length: {len(body)}\r\n\r\n".encode()
            + body
        )
        until()


def _stats(server: ServerProcess) -> dict[str, Any]:
    return dict(httpx.get(f"{server.url}/stats", timeout=30).json())


def _all_in_the_batcher(server: ServerProcess, requests: int) -> bool:
    """Whether `requests` requests of one batch each have reached the batcher, one still queued:
    a queued request means every worker computes one, and each batch done was one request."""
    stats = _stats(server)
    queued = stats["queue"]["requests"]
    return bool(queued >= 1 and queued + stats["engine"]["workers"] + stats["totals"]["batches"] >= requests)


def test_client_that_disconnects_before_dispatch_is_not_computed(
    start_server: Callable[..., ServerProcess], pairs: list[tuple[bytes, bytes]]
) -> None:
    # The slow fp32 engine: 32 pairs keep it busy for seconds (the int8 default takes about 0.6 s).
    server = start_server(
        VITAPES_MAX_BATCH_SIZE="8",
        VITAPES_MAX_PAIRS_PER_REQUEST="8",
        VITAPES_RUNTIME="onnxruntime",
        VITAPES_PRECISION="fp32",
    )
    v, t = pairs[0]
    eight = {"pairs": [{"visual": b64(v), "tactile": b64(t)}] * 8}
    blockers = threading.Thread(target=_post_many, args=(server.url, eight, 4))
    blockers.start()
    # The engine busy with 32 pairs, one 8-pair batch at a time: one computing, another queued behind.
    wait_until(lambda: _stats(server)["queue"]["pairs"] >= 8, timeout=60, what="an 8-pair request queued")
    one = json.dumps({"pairs": [{"visual": b64(v), "tactile": b64(t)}]}).encode()

    def one_queued() -> bool:  # the blockers' requests hold 8 pairs each
        return bool(_stats(server)["queue"]["pairs"] % 8 == 1)

    _raw_request_then_hang_up(
        server.port, one, until=lambda: wait_until(one_queued, timeout=60, what="the one-pair request to be queued")
    )
    blockers.join(120)
    stats = wait_until(
        lambda: (now := _stats(server))["engine"]["cancelled_requests"] >= 1 and now,
        timeout=30,
        what="the hung-up request to be counted cancelled",
    )
    assert stats["engine"]["cancelled_requests"] == 1
    assert stats["totals"]["pairs"] == 32  # the hung-up request's pair was never computed


def test_sigterm_drains_in_flight_work_and_exits_0(
    start_server: Callable[..., ServerProcess], pairs: list[tuple[bytes, bytes]]
) -> None:
    # The fp32 reference engine, the slowest: 32 pairs keep it busy for seconds, long enough to see
    # the drain refuse new work while accepted work finishes (the default int8 engine would be done).
    server = start_server(
        VITAPES_DRAIN_S="30",
        VITAPES_MAX_BATCH_SIZE="8",
        VITAPES_MAX_PAIRS_PER_REQUEST="8",
        VITAPES_RUNTIME="onnxruntime",
        VITAPES_PRECISION="fp32",
    )
    v, t = pairs[0]
    eight = {"pairs": [{"visual": b64(v), "tactile": b64(t)}] * 8}
    with ThreadPoolExecutor(4) as pool:
        in_flight = [pool.submit(httpx.post, f"{server.url}/predict", json=eight, timeout=120) for _ in range(4)]
        # All four accepted before the signal (one not yet in would be refused 503), and work left to drain.
        wait_until(
            lambda: _all_in_the_batcher(server, 4), timeout=60, what="the four requests in the batcher, one queued"
        )
        server.proc.send_signal(signal.SIGTERM)
        wait_until(lambda: "draining (readiness 503" in server.log(), timeout=30, what="the server to log its drain")
        with VitapesClient(server.url, timeout_s=30) as client:
            with pytest.raises(VitapesError) as ready:
                client.ready()
            with pytest.raises(VitapesError) as refused:
                client.predict(v, t)
        codes = [f.result().status_code for f in in_flight]
    assert (ready.value.status, ready.value.code) == (503, "not_ready")
    assert (refused.value.status, refused.value.code) == (503, "not_ready")
    assert codes == [200, 200, 200, 200]  # nothing that was accepted is lost
    assert server.proc.wait(40) == 0, server.log()


def test_runtime_references_survive_a_restart(
    start_server: Callable[..., ServerProcess], pairs: list[tuple[bytes, bytes]]
) -> None:
    v, t = pairs[2]
    first = start_server(VITAPES_API_KEY="k")
    with VitapesClient(first.url, api_key="k") as client:
        assert client.add_references([Reference("lab/bench-7", "Rubber", v, t)]).added == ["lab/bench-7"]
    assert first.stop() == 0
    second = start_server(VITAPES_API_KEY="k")
    with VitapesClient(second.url) as client:
        assert "lab/bench-7" in [r.id for r in client.references().items]
        assert client.predict(v, t, matches=1).results[0].matches[0].id == "lab/bench-7"


def test_a_corrupted_bundle_is_refused_at_start(tmp_path: Path, shipped_bundle: Path) -> None:
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(shipped_bundle, bad)
    with (bad / "references.npz").open("ab") as f:
        f.write(b"x")
    env = {"VITAPES_MODEL_DIR": str(bad), "VITAPES_PORT": "0", "PATH": "/usr/bin:/bin"}
    result = subprocess.run(
        [sys.executable, "-m", "service"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120, check=False
    )
    assert result.returncode != 0
    assert "references.npz: sha256" in result.stderr


def _client_loop(url: str, body: dict[str, Any], until: float) -> list[str]:
    """One keep-alive client posting until the server is gone: each outcome by kind."""
    outcomes = []
    with httpx.Client(timeout=60) as client:
        while time.monotonic() < until:
            try:
                r = client.post(f"{url}/predict", json=body)
            except httpx.ConnectError:
                outcomes.append("refused")  # the listener is closed: the drain is over
                break
            except httpx.TransportError as exc:
                outcomes.append(f"reset: {type(exc).__name__}")
                continue
            closes = r.headers.get("connection", "").lower() == "close"
            outcomes.append(f"{r.status_code}{' close' if closes else ''}")
            time.sleep(0.02)  # paces a robot's loop, not a flood: 50 requests/s at most per client
    return outcomes


def test_sigterm_under_load_answers_every_client_and_resets_none(
    start_server: Callable[..., ServerProcess], pairs: list[tuple[bytes, bytes]]
) -> None:
    server = start_server(VITAPES_DRAIN_S="20", VITAPES_MAX_BATCH_SIZE="4", VITAPES_MAX_PAIRS_PER_REQUEST="4")
    v, t = pairs[0]
    body = {"pairs": [{"visual": b64(v), "tactile": b64(t)}]}
    until = time.monotonic() + 60
    with ThreadPoolExecutor(8) as pool:
        loops = [pool.submit(_client_loop, server.url, body, until) for _ in range(8)]
        # Under load when the signal comes: about three answers per client (the loops run 60 s at most).
        wait_until(lambda: _stats(server)["totals"]["requests"] >= 24, timeout=30, what="24 requests answered")
        server.proc.send_signal(signal.SIGTERM)
        outcomes = [o for f in loops for o in f.result()]
    assert server.proc.wait(40) == 0, server.log()
    # A connection still in the kernel's accept queue when the listener closes would be reset by
    # the kernel: with 8 clients reconnecting after each 503 that race was seen 1 run in 7 until
    # the drain dropped new SYNs and emptied the queue before closing (service/server.py).
    resets = [o for o in outcomes if o.startswith("reset")]
    assert not resets, (resets, sorted(set(outcomes)))
    assert "200" in outcomes
    refused = [o for o in outcomes if o.startswith("503")]
    assert refused, sorted(set(outcomes))  # the drain refused new work ...
    assert all(o == "503 close" for o in refused), sorted(set(outcomes))  # ... and closed each connection
