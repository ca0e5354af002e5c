"""A model fed difference frames, served by a real uvicorn process: each pair names its tactile
sensor, whose no-contact frame the service subtracts; an unknown sensor is a clear 422."""

from __future__ import annotations

import base64
import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import onnxruntime as ort
import pytest

from model_export.synth import real_frames, write_no_contact_frame
from service.client import Pair, VitapesClient, kserve_body
from tests.helpers import ROOT, ServerProcess, encode, independent_preprocess
from vitapes_bundle.bundle import load_bundle
from vitapes_bundle.preprocess import load_rgb


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


@pytest.fixture(scope="module")
def frames_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """VITAPES_SENSOR_FRAMES: a sensor the bundle does not hold (here GelSight Mini's frame again)."""
    folder = tmp_path_factory.mktemp("frames")
    write_no_contact_frame("gelsight_mini", folder / "mini-unit-7.png")
    return folder


@pytest.fixture(scope="module")
def server(
    tmp_path_factory: pytest.TempPathFactory, tiny_reference_bundle: Path, frames_dir: Path
) -> Iterator[ServerProcess]:
    tmp = tmp_path_factory.mktemp("sensors")
    proc = ServerProcess(
        {
            "VITAPES_MODEL_DIR": str(tiny_reference_bundle),
            "VITAPES_DATA_DIR": str(tmp / "var"),
            "VITAPES_RUNTIME": "onnxruntime",
            "VITAPES_PRECISION": "fp32",
            "VITAPES_SENSOR_FRAMES": str(frames_dir),
        },
        tmp / "server.log",
    )
    proc.wait_ready()
    yield proc
    proc.stop()


@pytest.fixture(scope="module")
def pair(synth_dir: Path) -> tuple[bytes, bytes]:
    """A camera JPEG and a genuine GelSight Mini press frame as PNG."""
    return next(synth_dir.glob("*/video_frame/*.jpg")).read_bytes(), encode(real_frames("gelsight_mini")[5], ".png")


def test_model_lists_the_sensors_and_the_schema_offers_the_field(server: ServerProcess) -> None:
    info = httpx.get(f"{server.url}/model").json()
    assert info["sensors"] == ["gelsight", "gelsight_mini", "mini-unit-7"]
    assert info["preprocess"]["tactile_reference"]["trained_on"] == "gelsight"
    schema = httpx.get(f"{server.url}/openapi.json").json()["components"]["schemas"]["ImagePair"]
    assert "sensor" in schema["properties"]


def test_each_sensor_is_taken_against_its_own_frame(
    server: ServerProcess, tiny_reference_bundle: Path, pair: tuple[bytes, bytes]
) -> None:
    manifest = json.loads((tiny_reference_bundle / "manifest.json").read_text())
    session = ort.InferenceSession(str(tiny_reference_bundle / "model.onnx"), providers=["CPUExecutionProvider"])
    visual, tactile = pair
    frames = {
        s: (tiny_reference_bundle / f).read_bytes()
        for s, f in manifest["preprocess"]["tactile_reference"]["frames"].items()
    }
    with VitapesClient(server.url) as client:
        for sensor, frame in [(None, frames["gelsight"]), ("gelsight_mini", frames["gelsight_mini"])]:
            feeds = {
                "visual": independent_preprocess(visual, manifest["inputs"]["visual"], manifest["preprocess"]),
                "tactile": independent_preprocess(
                    tactile, manifest["inputs"]["tactile"], manifest["preprocess"], frame
                ),
            }
            want = session.run(["embedding"], feeds)[0][0]
            got = client.embed(visual, tactile, sensor=sensor).embeddings[0]
            np.testing.assert_allclose(got, want / np.linalg.norm(want), atol=1e-4)
        # the folder's unit holds GelSight Mini's frame: the same answer as the bundled one
        mini = client.embed(visual, tactile, sensor="gelsight_mini").embeddings[0]
        unit = client.embed(visual, tactile, sensor="mini-unit-7").embeddings[0]
        np.testing.assert_allclose(unit, mini, atol=1e-6)
        plain = client.embed(visual, tactile).embeddings[0]
        assert not np.allclose(plain, mini, atol=1e-3)  # the frame subtracted matters


def test_multipart_and_kserve_take_the_sensor_too(
    server: ServerProcess, tiny_reference_bundle: Path, pair: tuple[bytes, bytes]
) -> None:
    visual, tactile = pair
    with VitapesClient(server.url) as client:
        want = client.predict(visual, tactile, sensor="gelsight_mini", top_k=1).results[0].predictions
        files = {"visual": ("v.jpg", visual, "image/jpeg"), "tactile": ("t.png", tactile, "image/png")}
        form = httpx.post(
            f"{server.url}/predict", files=files, data={"sensor": "gelsight_mini", "top_k": "1"}, timeout=60
        )
        assert form.status_code == 200, form.text
        assert form.json()["results"][0]["predictions"]["category"][0]["label"] == want["category"][0].label
        info = client.model()
        frame = (tiny_reference_bundle / "sensors" / "gelsight_mini.png").read_bytes()
        with pytest.raises(ValueError, match="sensor_frames="):
            kserve_body(info, [Pair(visual, tactile, sensor="gelsight_mini")])
        body = kserve_body(info, [Pair(visual, tactile, sensor="gelsight_mini")], {"gelsight_mini": frame})
    out = httpx.post(f"{server.url}/v2/models/{info['name']}/infer", json=body, timeout=60).json()
    logits = np.array(next(o for o in out["outputs"] if o["name"] == "category_logits")["data"])
    labels = info["outputs"]["heads"][0]["labels"]
    assert labels[int(logits.argmax())] == want["category"][0].label


def test_the_frames_are_served_and_the_cli_fetches_them(
    server: ServerProcess, tiny_reference_bundle: Path, pair: tuple[bytes, bytes], tmp_path: Path
) -> None:
    mini = tiny_reference_bundle / "sensors" / "gelsight_mini.png"
    r = httpx.get(f"{server.url}/model/sensors/gelsight_mini", timeout=30)
    assert r.status_code == 200
    assert r.headers["content-type"] == "image/png"
    spec = load_bundle(tiny_reference_bundle).tactile_spec_for("gelsight_mini")
    assert np.array_equal(load_rgb(r.content, spec), spec.reference)  # type: ignore[arg-type]
    missing = httpx.get(f"{server.url}/model/sensors/digit", timeout=30)
    assert missing.status_code == 404
    assert missing.json()["error"]["code"] == "unknown_sensor"
    (tmp_path / "v.jpg").write_bytes(pair[0])
    (tmp_path / "t.png").write_bytes(pair[1])

    def cli(*extra: str) -> dict:  # type: ignore[type-arg]
        out = subprocess.run(
            [
                sys.executable,
                "-m",
                "service.client",
                "kserve-body",
                str(tmp_path / "v.jpg"),
                str(tmp_path / "t.png"),
                "--url",
                server.url,
                "--sensor",
                "gelsight_mini",
                *extra,
            ],
            cwd=ROOT,
            capture_output=True,
            text=True,
            check=True,
            timeout=120,
        )
        return json.loads(out.stdout)  # type: ignore[no-any-return]

    assert cli() == cli("--sensor-frame", str(mini))


@pytest.mark.parametrize(("sensor", "code"), [("digit", "unknown_sensor"), ("a b", "invalid_request")])
def test_an_unknown_sensor_is_a_422_that_names_the_known_ones(
    server: ServerProcess, pair: tuple[bytes, bytes], sensor: str, code: str
) -> None:
    visual, tactile = pair
    good = {"visual": b64(visual), "tactile": b64(tactile)}
    body = {"pairs": [good, {**good, "sensor": sensor}]}
    r = httpx.post(f"{server.url}/predict", json=body, timeout=60)
    assert r.status_code == 422, r.text
    error = r.json()["error"]
    assert error["code"] == code
    if code == "unknown_sensor":
        assert "pairs[1].sensor" in error["message"]
        assert "gelsight, gelsight_mini, mini-unit-7" in error["message"]
    files = {"visual": ("v.jpg", visual, "image/jpeg"), "tactile": ("t.png", tactile, "image/png")}
    form = httpx.post(f"{server.url}/predict", files=files, data={"sensor": sensor}, timeout=60)
    assert form.status_code == 422, form.text
    assert httpx.post(f"{server.url}/predict", json={"pairs": [good]}, timeout=60).status_code == 200


def test_a_model_fed_plain_frames_refuses_a_sensor(shared_plain: ServerProcess, pair: tuple[bytes, bytes]) -> None:
    visual, tactile = pair
    r = httpx.post(
        f"{shared_plain.url}/predict",
        timeout=60,
        json={"pairs": [{"visual": b64(visual), "tactile": b64(tactile), "sensor": "gelsight"}]},
    )
    assert r.status_code == 422, r.text
    assert "takes tactile frames as they are" in r.json()["error"]["message"]


@pytest.fixture(scope="module")
def shared_plain(tmp_path_factory: pytest.TempPathFactory, tiny_bundle: Path) -> Iterator[ServerProcess]:
    tmp = tmp_path_factory.mktemp("plain")
    proc = ServerProcess(
        {"VITAPES_MODEL_DIR": str(tiny_bundle), "VITAPES_DATA_DIR": str(tmp / "var")}, tmp / "server.log"
    )
    proc.wait_ready()
    yield proc
    proc.stop()
