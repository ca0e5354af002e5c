"""One server, several models, new versions without downtime, through real server processes: the
shipped repository served at once (material, its Minimal size, and grasp), requests naming their model; a new
version swapped in five times under 16 clients with no request lost and every answer naming the
version that computed it; a load that fails leaving the served version; a load asking for what the
server does not do refused; unload and load, tritonclient's too; polling."""

from __future__ import annotations

import json
import os
import shutil
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest
import tritonclient.http as thttp
from tritonclient.utils import InferenceServerException

from service.client import Pair, VitapesClient, VitapesError, predict_body
from tests.helpers import ROOT, ServerProcess, proc_status_kib, wait_for, wait_until

MATERIAL = ROOT / "models" / "vitapes-tag-synth"
GRASP = ROOT / "models" / "vitapes-grasp-synth"
MINIMAL = ROOT / "models" / "vitapes-tag-synth-minimal"
FAST = {  # no probe, no warm-up: the start takes a second or two
    "VITAPES_RUNTIME": "onnxruntime",
    "VITAPES_PRECISION": "fp32",
    "VITAPES_WARMUP": "false",
}


def bundle_version(repo: Path, number: int, version: str, source: Path = MATERIAL) -> Path:
    """repo/material/<number>/: the source bundle (hard links) with its manifest's version set."""
    folder = repo / "material" / str(number)
    folder.mkdir(parents=True)
    for path in source.rglob("*"):
        target = folder / path.relative_to(source)
        if path.is_dir():
            target.mkdir(exist_ok=True)
        elif path.name != "manifest.json":
            target.parent.mkdir(parents=True, exist_ok=True)
            os.link(path, target)
    manifest = json.loads((source / "manifest.json").read_text())
    manifest["version"] = version
    (folder / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return folder


def grasp_pair(grasp_dir: Path) -> tuple[bytes, bytes, bytes]:
    """A grasp of the synthetic set: its camera frame and its two jaws' GelSight frames."""
    import h5py

    with h5py.File(sorted(grasp_dir.glob("*.h5"))[0]) as f:
        return tuple(f["0"][k][()].tobytes() for k in ("kinectA_rgb_during", "gelsightA_during", "gelsightB_during"))  # type: ignore[return-value]


def test_the_shipped_repository_is_served_by_one_server(
    start_server: Callable[..., ServerProcess], pairs: list[tuple[bytes, bytes]], grasp_dir: Path
) -> None:
    server = start_server(VITAPES_MODEL_DIR=None, VITAPES_MODEL_REPOSITORY=str(ROOT / "models"), **FAST)
    with VitapesClient(server.url) as client:
        listed = client.models()
        assert listed["default"] == "vitapes-tag-synth"
        states = {m["name"]: (m["state"], m["version"]) for m in listed["models"]}
        assert states["vitapes-tag-synth"][0] == "ready"
        assert states["vitapes-grasp-synth"][0] == "ready"
        assert states["vitapes-tag-synth-minimal"][0] == "ready"
        assert all(m["memory_bytes"] for m in listed["models"])
        # no model named: the default one
        assert client.predict(*pairs[0]).model.name == "vitapes-tag-synth"
    with VitapesClient(server.url, model="vitapes-tag-synth-minimal") as small:
        answer = small.predict(*pairs[0])
        assert answer.model.name == "vitapes-tag-synth-minimal"
        assert set(answer.results[0].predictions) == {"category", "hardness", "texture"}
    camera, jaw_a, jaw_b = grasp_pair(grasp_dir)
    with VitapesClient(server.url, model="vitapes-grasp-synth") as grasp:
        answer = grasp.predict(camera, jaw_a, tactile_b=jaw_b, matches=2)
        assert answer.model.name == "vitapes-grasp-synth"
        assert set(answer.results[0].predictions) == {"grasp"}
        assert grasp.model()["name"] == "vitapes-grasp-synth"
        assert grasp.references().model.name == "vitapes-grasp-synth"
    # the body's `model` field, and the multipart form's
    body = json.loads(predict_body([Pair(camera, jaw_a, jaw_b)]))
    r = httpx.post(f"{server.url}/predict", json={**body, "model": "vitapes-grasp-synth"}, timeout=60)
    assert r.status_code == 200, r.text
    assert r.json()["model"]["name"] == "vitapes-grasp-synth"
    files = {"visual": camera, "tactile": jaw_a, "tactile_b": jaw_b}
    r = httpx.post(f"{server.url}/predict", files=files, data={"model": "vitapes-grasp-synth"}, timeout=60)
    assert r.status_code == 200, r.text
    r = httpx.post(f"{server.url}/predict", json={**body, "model": "nope"}, timeout=60)
    assert r.status_code == 404
    assert "no model named 'nope'" in r.json()["error"]["message"]
    # KServe v2 names the model in the path, with or without its version
    version = httpx.get(f"{server.url}/v2/models/vitapes-grasp-synth").json()["versions"][0]
    assert httpx.get(f"{server.url}/v2/models/vitapes-grasp-synth/versions/{version}/ready").status_code == 200
    assert httpx.get(f"{server.url}/v2/models/vitapes-grasp-synth/versions/0.0.0/ready").status_code == 404
    index = httpx.post(f"{server.url}/v2/repository/index").json()
    assert {(m["name"], m["state"]) for m in index} >= {
        ("vitapes-tag-synth", "READY"),
        ("vitapes-grasp-synth", "READY"),
        ("vitapes-tag-synth-minimal", "READY"),
    }
    # per model: /stats and /metrics
    stats = httpx.get(f"{server.url}/stats").json()
    assert set(stats["models"]) == {"vitapes-tag-synth", "vitapes-grasp-synth", "vitapes-tag-synth-minimal"}
    assert stats["models"]["vitapes-grasp-synth"]["totals"]["requests"] == 3  # the three predictions above
    metrics = httpx.get(f"{server.url}/metrics").text
    assert 'vitapes_pairs_total{model="vitapes-grasp-synth"}' in metrics
    assert 'vitapes_queue_depth_pairs{model="vitapes-tag-synth"}' in metrics


def test_the_minimal_model_serves_alone(
    start_server: Callable[..., ServerProcess], pairs: list[tuple[bytes, bytes]]
) -> None:
    """`VITAPES_MODEL_DIR=models/vitapes-tag-synth-minimal make serve`: the service's own defaults
    (engine chosen by `auto`, warm-up), real pairs in, the Minimal model's answers out."""
    server = start_server(VITAPES_MODEL_DIR=str(MINIMAL))
    with VitapesClient(server.url) as client:
        described = client.model()
        assert described["name"] == "vitapes-tag-synth-minimal"
        assert described["architecture"]["depth"] == 3
        for visual, tactile in pairs:
            answer = client.predict(visual, tactile, matches=3)
            assert answer.model.name == "vitapes-tag-synth-minimal"
            result = answer.results[0]
            assert set(result.predictions) == {"category", "hardness", "texture"}
            assert len(result.matches) == 3


def test_five_swaps_under_16_clients_lose_no_request(
    start_server: Callable[..., ServerProcess], pairs: list[tuple[bytes, bytes]], tmp_path: Path
) -> None:
    repo = tmp_path / "repo"
    bundle_version(repo, 1, "1.0.0")
    server = start_server(VITAPES_MODEL_DIR=None, VITAPES_MODEL_REPOSITORY=str(repo), VITAPES_API_KEY="k", **FAST)
    body = predict_body([Pair(*pairs[0])], matches=1)
    answers: list[tuple[int, str | None]] = []
    stop = threading.Event()

    def client() -> None:
        with httpx.Client(base_url=server.url, timeout=60) as http:
            while not stop.is_set():
                r = http.post("/predict", content=body, headers={"content-type": "application/json"})
                answers.append((r.status_code, r.json()["model"]["version"] if r.status_code == 200 else r.text))

    threads = [threading.Thread(target=client, daemon=True) for _ in range(16)]
    for t in threads:
        t.start()
    assert wait_for(lambda: len(answers) >= 16, 60), f"{len(answers)} answers"
    rss_one = proc_status_kib(server.proc.pid, "VmRSS")
    versions = ["1.0.0"]
    with VitapesClient(server.url, api_key="k") as admin:
        for k in range(2, 7):
            versions.append(f"1.0.{k}")
            bundle_version(repo, k, versions[-1])
            seen = len(answers)
            loaded = admin.load_model("vitapes-tag-synth")
            assert (loaded["state"], loaded["version"]) == ("ready", versions[-1]), loaded
            # served on, by the new version
            assert wait_for(lambda seen=seen: len(answers) >= seen + 16, 60), f"{len(answers) - seen} answers"
            if k > 2:
                shutil.rmtree(repo / "material" / str(k - 1))  # an old version's files may go once it is retired
            assert wait_for(lambda: not admin.models()["models"][0]["retiring"], 60), admin.models()
    stop.set()
    for t in threads:
        t.join(60)
    failed = [a for a in answers if a[0] != 200]
    assert not failed, failed[:5]
    assert {v for _, v in answers} <= set(versions)
    assert {v for _, v in answers[-16:]} == {versions[-1]}  # the last answers: the last version
    assert len({v for _, v in answers}) >= 4  # the swaps happened while the clients were answered
    rss_after = proc_status_kib(server.proc.pid, "VmRSS")
    # The old versions' memory went back: the server's malloc arena cap (VITAPES_MALLOC_ARENAS) keeps
    # it so; with glibc's default this bound failed about one run in five (bench.swap_memory).
    assert rss_after < rss_one * 1.25, (rss_one, rss_after)
    assert "malloc arenas: at most 2" in server.log()


def test_a_failed_load_leaves_the_served_version_and_says_why(
    start_server: Callable[..., ServerProcess], pairs: list[tuple[bytes, bytes]], tmp_path: Path
) -> None:
    repo = tmp_path / "repo"
    bundle_version(repo, 1, "1.0.0")
    server = start_server(VITAPES_MODEL_DIR=None, VITAPES_MODEL_REPOSITORY=str(repo), **FAST)
    broken = bundle_version(repo, 2, "2.0.0")
    (broken / "references.npz").unlink()
    (broken / "references.npz").write_bytes(b"not the file the manifest hashed")
    with VitapesClient(server.url) as client:
        with pytest.raises(VitapesError) as caught:
            client.load_model("vitapes-tag-synth")
        assert (caught.value.status, caught.value.code) == (400, "load_failed")
        assert "2.0.0" in caught.value.message
        assert "references.npz" in caught.value.message
        row = client.models()["models"][0]
        assert (row["state"], row["version"]) == ("ready", "1.0.0")
        assert "references.npz" in row["error"]
        assert client.predict(*pairs[0]).model.version == "1.0.0"
        # unload: 404 naming how to load it again; load: served again
        client.unload_model("vitapes-tag-synth")
        with pytest.raises(VitapesError) as gone:
            client.predict(*pairs[0])
        assert gone.value.status == 404
        assert "/v2/repository/models/vitapes-tag-synth/load" in gone.value.message
        shutil.rmtree(broken)
        assert client.load_model("vitapes-tag-synth")["version"] == "1.0.0"
        assert client.predict(*pairs[0]).model.version == "1.0.0"
    # tritonclient: a config override is refused, not loaded from the folder as if unsaid; its
    # unload (which always sends unload_dependents false) and its plain load go through
    triton = thttp.InferenceServerClient(server.url.removeprefix("http://"))
    with pytest.raises(InferenceServerException) as refused:
        triton.load_model("vitapes-tag-synth", config='{"max_batch_size": 4}')
    assert "load parameter 'config' is not supported" in str(refused.value.message())
    assert "VITAPES_MODEL_REPOSITORY" in str(refused.value.message())
    triton.unload_model("vitapes-tag-synth")
    assert not triton.is_model_ready("vitapes-tag-synth")
    triton.load_model("vitapes-tag-synth")
    assert triton.is_model_ready("vitapes-tag-synth")


def test_polling_loads_a_new_version_by_itself(
    start_server: Callable[..., ServerProcess], pairs: list[tuple[bytes, bytes]], tmp_path: Path
) -> None:
    repo = tmp_path / "repo"
    bundle_version(repo, 1, "1.0.0")
    server = start_server(
        VITAPES_MODEL_DIR=None, VITAPES_MODEL_REPOSITORY=str(repo), VITAPES_REPOSITORY_POLL_S="0.5", **FAST
    )
    bundle_version(repo, 2, "1.1.0")

    def served() -> Any:
        return httpx.get(f"{server.url}/models").json()["models"][0]["version"]

    assert wait_for(lambda: served() == "1.1.0", 60), served()
    with VitapesClient(server.url) as client:
        assert client.predict(*pairs[0]).model.version == "1.1.0"
    # The replaced version is stopped and freed after the swap: its traceback, if any, would come then.
    wait_until(lambda: " 1.0.0 retired" in server.log(), timeout=60, what="version 1.0.0 to be retired")
    assert "Traceback" not in server.log()
