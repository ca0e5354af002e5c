"""Two-sensor bundles (6 tactile channels) through a real uvicorn process: `tactile_b` in JSON and
multipart, 422 naming the field when it is missing or surplus, KServe v2 metadata, and the parity
of the service with an independent client that reads only manifest.json (within 1e-4)."""

from __future__ import annotations

import base64
import json
from collections.abc import Iterator
from pathlib import Path

import cv2
import h5py
import httpx
import numpy as np
import onnxruntime as ort
import pytest

from tests.helpers import ROOT, ServerProcess, encode

GRASP_BUNDLE = ROOT / "models" / "vitapes-grasp-synth"


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def independent_tensor(images: list[bytes], entries: list[dict]) -> np.ndarray:  # type: ignore[type-arg]
    """A client that reads only manifest.json: decode, RGB, INTER_AREA resize, normalise each image by
    its own entry, and place it in the entry's channels of the ONNX input."""
    parts = []
    for data, entry in sorted(zip(images, entries, strict=True), key=lambda de: de[1].get("channels", [0, 3])[0]):
        img = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        h, w = entry["size"]
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
        img = (img - np.array(entry["mean"], np.float32)) / np.array(entry["std"], np.float32)
        parts.append(img.transpose(2, 0, 1))
    return np.concatenate(parts)[None]


def softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


@pytest.fixture(scope="module")
def triples(grasp_dir: Path, gelsight_frames: np.ndarray) -> list[tuple[bytes, bytes, bytes]]:
    """Real files: the grasp set's camera JPEGs, genuine GelSight frames as the two jaws (JPEG, PNG)."""
    with h5py.File(sorted(grasp_dir.glob("*.h5"))[0]) as f:
        cams = [f[k]["kinectA_rgb_during"][()].tobytes() for k in ("0", "1")]
        jaw = f["0"]["gelsightB_during"][()].tobytes()
    return [
        (cams[0], encode(gelsight_frames[2], ".jpg"), encode(gelsight_frames[5], ".png")),
        (cams[1], jaw, encode(gelsight_frames[0], ".jpg")),
    ]


def bundles() -> list[str]:
    return ["tiny", "shipped"] if (GRASP_BUNDLE / "manifest.json").exists() else ["tiny"]


@pytest.fixture(scope="module", params=bundles())
def grasp_server(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[tuple[ServerProcess, Path]]:
    """The fp32 reference engine serving a 6-channel bundle: the tiny random one, and the shipped one."""
    bundle = request.getfixturevalue("tiny_grasp_bundle") if request.param == "tiny" else GRASP_BUNDLE
    tmp = tmp_path_factory.mktemp("grasp-e2e")
    server = ServerProcess(
        {
            "VITAPES_MODEL_DIR": str(bundle),
            "VITAPES_DATA_DIR": str(tmp / "var"),
            "VITAPES_RUNTIME": "onnxruntime",
            "VITAPES_PRECISION": "fp32",
            "VITAPES_INTRA_OP_THREADS": "2",
        },
        tmp / "server.log",
    )
    server.wait_ready()
    yield server, bundle
    server.stop()


def test_service_equals_onnxruntime_run_independently(
    grasp_server: tuple[ServerProcess, Path], triples: list[tuple[bytes, bytes, bytes]]
) -> None:
    server, bundle = grasp_server
    manifest = json.loads((bundle / "manifest.json").read_text())
    assert manifest["architecture"]["tactile_channels"] == 6
    inputs = manifest["inputs"]
    session = ort.InferenceSession(str(bundle / "model.onnx"), providers=["CPUExecutionProvider"])
    names = ["embedding", *(h["onnx_name"] for h in manifest["outputs"]["heads"])]
    for v, ta, tb in triples:
        feeds = {
            "visual": independent_tensor([v], [inputs["visual"]]),
            "tactile": independent_tensor([ta, tb], [inputs["tactile"], inputs["tactile_b"]]),
        }
        assert feeds["tactile"].shape[1] == 6
        ref = dict(zip(names, session.run(names, feeds), strict=True))
        body = {
            "pairs": [{"visual": b64(v), "tactile": b64(ta), "tactile_b": b64(tb)}],
            "top_k": 100,
            "include_embedding": True,
        }
        r = httpx.post(f"{server.url}/predict", json=body, timeout=60)
        assert r.status_code == 200, r.text
        got = r.json()["results"][0]
        np.testing.assert_allclose(
            got["embedding"], ref["embedding"][0] / np.linalg.norm(ref["embedding"][0]), atol=1e-4
        )
        for head in manifest["outputs"]["heads"]:
            served = {p["label"]: p["score"] for p in got["predictions"][head["name"]]}
            np.testing.assert_allclose(
                [served[lab] for lab in head["labels"]], softmax(ref[head["onnx_name"]][0]), atol=1e-4
            )
        assert got["matches"], "the bundled references answer zero-shot matches"
        infer = {
            "inputs": [
                {"name": k, "shape": list(a.shape), "datatype": "FP32", "data": a.ravel().tolist()}
                for k, a in feeds.items()
            ]
        }
        out = httpx.post(f"{server.url}/v2/models/{manifest['name']}/infer", json=infer, timeout=60).json()
        by_name = {o["name"]: np.array(o["data"]).reshape(o["shape"]) for o in out["outputs"]}
        for name in names:
            np.testing.assert_allclose(by_name[name], ref[name], atol=1e-4)


def test_grasp_head_multipart_and_metadata(
    grasp_server: tuple[ServerProcess, Path], triples: list[tuple[bytes, bytes, bytes]]
) -> None:
    server, bundle = grasp_server
    manifest = json.loads((bundle / "manifest.json").read_text())
    v, ta, tb = triples[0]
    files = {
        "visual": ("cam.jpg", v, "image/jpeg"),
        "tactile": ("a.jpg", ta, "image/jpeg"),
        "tactile_b": ("b.png", tb, "image/png"),
    }
    m = httpx.post(f"{server.url}/predict", files=files, data={"top_k": "2"}, timeout=60)
    assert m.status_code == 200, m.text
    ranked = m.json()["results"][0]["predictions"]["grasp"]
    assert sorted(p["label"] for p in ranked) == ["failure", "success"]
    assert abs(sum(p["score"] for p in ranked) - 1) < 1e-5
    body = {"pairs": [{"visual": b64(v), "tactile": b64(ta), "tactile_b": b64(tb)}], "top_k": 2}
    j = httpx.post(f"{server.url}/predict", json=body, timeout=60).json()["results"][0]["predictions"]["grasp"]
    np.testing.assert_allclose([p["score"] for p in ranked], [p["score"] for p in j], atol=1e-5)
    e = httpx.post(f"{server.url}/embed", files=files, timeout=60)
    assert e.status_code == 200, e.text
    meta = httpx.get(f"{server.url}/v2/models/{manifest['name']}", timeout=10).json()
    shapes = {i["name"]: i["shape"] for i in meta["inputs"]}
    size = manifest["inputs"]["tactile"]["size"]
    assert shapes == {"visual": [-1, 3, *size], "tactile": [-1, 6, *size]}
    model = httpx.get(f"{server.url}/model", timeout=10).json()
    assert model["inputs"]["tactile_b"]["channels"] == [3, 6]


def test_a_missing_second_frame_is_a_422_naming_it(
    grasp_server: tuple[ServerProcess, Path], triples: list[tuple[bytes, bytes, bytes]]
) -> None:
    server, _ = grasp_server
    v, ta, tb = triples[0]
    body = {
        "pairs": [{"visual": b64(v), "tactile": b64(ta), "tactile_b": b64(tb)}, {"visual": b64(v), "tactile": b64(ta)}]
    }
    r = httpx.post(f"{server.url}/predict", json=body, timeout=60)
    assert r.status_code == 422, r.text
    assert r.json()["error"]["code"] == "invalid_request"
    assert "pairs[1].tactile_b" in r.json()["error"]["message"]
    assert "6 tactile channels" in r.json()["error"]["message"]
    files = {"visual": ("cam.jpg", v, "image/jpeg"), "tactile": ("a.jpg", ta, "image/jpeg")}
    m = httpx.post(f"{server.url}/predict", files=files, timeout=60)
    assert m.status_code == 422, m.text
    assert "tactile_b" in m.json()["error"]["message"]


def test_a_surplus_second_frame_is_a_422_on_a_one_sensor_model(
    shared_server: ServerProcess, triples: list[tuple[bytes, bytes, bytes]]
) -> None:
    v, ta, tb = triples[0]
    body = {"pairs": [{"visual": b64(v), "tactile": b64(ta), "tactile_b": b64(tb)}]}
    r = httpx.post(f"{shared_server.url}/predict", json=body, timeout=60)
    assert r.status_code == 422, r.text
    assert "pairs[0].tactile_b: not accepted" in r.json()["error"]["message"]
    files = {
        "visual": ("cam.jpg", v, "image/jpeg"),
        "tactile": ("a.jpg", ta, "image/jpeg"),
        "tactile_b": ("b.png", tb, "image/png"),
    }
    m = httpx.post(f"{shared_server.url}/predict", files=files, timeout=60)
    assert m.status_code == 422, m.text
    assert "tactile_b" in m.json()["error"]["message"]
    meta = httpx.get(f"{shared_server.url}/v2/models/vitapes-tag-synth", timeout=10).json()
    assert {i["name"]: i["shape"][1] for i in meta["inputs"]} == {"visual": 3, "tactile": 3}


def test_the_served_schema_says_which_tactile_frames_the_bundle_takes(
    grasp_server: tuple[ServerProcess, Path], shared_server: ServerProcess
) -> None:
    def bodies(url: str) -> list[dict]:
        spec = httpx.get(f"{url}/openapi.json", timeout=10).json()
        schemas = spec["components"]["schemas"]
        forms = [
            op["requestBody"]["content"]["multipart/form-data"]["schema"]
            for item in spec["paths"].values()
            for op in item.values()
            if "multipart/form-data" in op.get("requestBody", {}).get("content", {})
        ]
        assert len(forms) == 2  # /predict and /embed
        return [schemas["ImagePair"], schemas["ReferenceIn"], *forms]

    for body in bodies(grasp_server[0].url):
        assert "tactile_b" in body["required"]
        assert body["properties"]["tactile_b"]["type"] == "string"
    for body in bodies(shared_server.url):
        assert "tactile_b" not in body["properties"]
        assert "tactile_b" not in body.get("required", [])
