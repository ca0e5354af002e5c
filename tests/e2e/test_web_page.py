"""The web page at / and the docs at /docs and /redoc, in a real browser (Debian's chromium driven by
Playwright) against a real server. Every request to a host other than 127.0.0.1 is aborted and
recorded: the pages must work, and ask for nothing, without the internet."""

from __future__ import annotations

import io
import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import httpx
import numpy as np
import pytest

from service.client import VitapesClient
from tests.helpers import ROOT, ServerProcess
from tests.support.browser import chromium_path

pytestmark = pytest.mark.slow  # a browser start and page loads: seconds
EXAMPLES = ROOT / "examples"
WAIT_MS = 30_000


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=chromium_path(), args=["--no-sandbox"])
        yield b
        b.close()


class Offline:
    """A page whose requests outside 127.0.0.1 are aborted and kept, with its script errors."""

    def __init__(self, browser: Any) -> None:
        self.outside: list[str] = []
        self.errors: list[str] = []
        self.context = browser.new_context(viewport={"width": 1280, "height": 1000})
        self.context.route("**/*", self._route)
        self.page = self.context.new_page()
        self.page.on("pageerror", lambda exc: self.errors.append(str(exc)))

    def _route(self, route: Any) -> None:
        if urlparse(route.request.url).hostname == "127.0.0.1":
            route.continue_()
        else:
            self.outside.append(route.request.url)
            route.abort()


@pytest.fixture
def offline(browser: Any) -> Iterator[Offline]:
    view = Offline(browser)
    yield view
    view.context.close()
    assert view.outside == [], "the page asked for something outside 127.0.0.1"
    assert view.errors == [], "the page's script failed"


def _gif(frame_bgr: np.ndarray) -> bytes:
    from PIL import Image

    out = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(frame_bgr[:, :, ::-1])).save(out, format="GIF")
    return out.getvalue()


def _example(name: str) -> tuple[Path, Path]:
    return EXAMPLES / name / "visual.jpg", EXAMPLES / name / "tactile.png"


def test_the_example_pair_gives_predictions_and_matches(shared_server: ServerProcess, offline: Offline) -> None:
    page = offline.page
    page.goto(f"{shared_server.url}/")
    page.wait_for_selector("#example option[value='2']", state="attached", timeout=WAIT_MS)
    page.select_option("#example", label="synth-glass (Glass)")
    page.click("#use-example")
    page.wait_for_selector(".drop[data-field='tactile'].filled", timeout=WAIT_MS)
    widths = page.eval_on_selector_all(".drop.filled img", "imgs => imgs.map(i => i.naturalWidth)")
    assert widths == [320, 320]  # both previews decoded and shown
    assert "vitapes-tag-synth" in page.inner_text("#model")
    page.click("#predict")
    page.wait_for_selector(".head[data-head='category'] .bar", timeout=WAIT_MS)

    with VitapesClient(shared_server.url) as client:
        expected = client.predict(*_example("synth-glass"), top_k=3, matches=5).results[0]
    for head, ranked in expected.predictions.items():
        shown = page.eval_on_selector_all(f".head[data-head='{head}'] .bar-label", "els => els.map(e => e.textContent)")
        assert shown == [p.label for p in ranked], head
    rows = page.eval_on_selector_all(
        "#matches-table tbody tr", "rows => rows.map(r => [...r.cells].map(c => c.textContent))"
    )
    assert [r[:2] for r in rows] == [[m.id, m.label] for m in expected.matches]
    assert [float(r[2]) for r in rows] == pytest.approx([m.similarity for m in expected.matches], abs=2e-3)
    assert "on the server: queue" in page.inner_text("#timing")
    assert page.is_hidden("#error")


def test_the_live_stream_sends_the_examples_and_shows_every_answer_in_order(
    shared_server: ServerProcess, offline: Offline
) -> None:
    page = offline.page
    page.goto(f"{shared_server.url}/")
    page.wait_for_selector("#stream-start:not([disabled])", timeout=WAIT_MS)
    page.select_option("#stream-rate", "10")
    page.fill("#stream-seconds", "2")
    page.click("#stream-start")
    page.wait_for_selector("#stream-summary[data-state='done']", timeout=WAIT_MS)
    summary = page.inner_text("#stream-summary")
    answered = int(page.get_attribute("#stream-summary", "data-answered") or 0)
    dropped = int(page.get_attribute("#stream-summary", "data-dropped") or 0)
    assert "20 frames sent" in summary, summary
    assert answered + dropped == 20, summary
    assert answered >= 1
    assert "0 failed" in summary
    ids = page.eval_on_selector_all("#stream-table tbody tr", "rows => rows.map(r => Number(r.dataset.id))")
    assert ids == list(range(19, 19 - len(ids), -1))  # the newest first, every frame answered in order
    categories = page.eval_on_selector_all("#stream-table tbody tr td:nth-child(3)", "cs => cs.map(c => c.textContent)")
    assert any(c.split(" ")[0] in {"Glass", "Concrete", "Plastic"} for c in categories), categories
    assert page.is_hidden("#error")
    assert not offline.errors
    assert not offline.outside


def test_an_example_of_another_sensor_selects_it_and_predicts_with_it(
    shared_server: ServerProcess, offline: Offline
) -> None:
    """The shipped model is fed difference frames: the page offers its sensors, the training one
    first; the GelSight Mini example selects gelsight_mini, and the answer is the API's with it."""
    page = offline.page
    page.goto(f"{shared_server.url}/")
    page.wait_for_selector("#sensor-option:not([hidden])", timeout=WAIT_MS)
    model = httpx.get(f"{shared_server.url}/model", timeout=10).json()
    options = page.eval_on_selector_all("#sensor option", "os => os.map(o => o.value)")
    assert options[0] == model["preprocess"]["tactile_reference"]["trained_on"]
    assert sorted(options) == model["sensors"]
    page.wait_for_selector("#example option[value='5']", state="attached", timeout=WAIT_MS)
    page.select_option("#example", label="synth-glass-mini (Glass)")
    page.click("#use-example")
    page.wait_for_selector(".drop[data-field='tactile'].filled", timeout=WAIT_MS)
    assert page.input_value("#sensor") == "gelsight_mini"
    with page.expect_request(f"{shared_server.url}/predict") as request:
        page.click("#predict")
    assert b'name="sensor"\r\n\r\ngelsight_mini' in (request.value.post_data_buffer or b"")
    page.wait_for_selector(".head[data-head='category'] .bar", timeout=WAIT_MS)
    with VitapesClient(shared_server.url) as client:
        expected = client.predict(*_example("synth-glass-mini"), sensor="gelsight_mini").results[0]
    shown = page.eval_on_selector_all(".head[data-head='category'] .bar-label", "els => els.map(e => e.textContent)")
    assert shown == [p.label for p in expected.predictions["category"]]


def test_a_gif_shows_the_servers_error(
    shared_server: ServerProcess, offline: Offline, gelsight_frames: np.ndarray
) -> None:
    page = offline.page
    page.goto(f"{shared_server.url}/")
    visual, _ = _example("synth-concrete")
    page.set_input_files(".drop[data-field='visual'] input[type=file]", str(visual))
    # The tactile image is dropped on its zone, as a person would drag a file from the desktop.
    gif = list(_gif(gelsight_frames[3]))
    transfer = page.evaluate_handle(
        """bytes => {
        const dt = new DataTransfer();
        dt.items.add(new File([new Uint8Array(bytes)], "press.gif", { type: "image/gif" }));
        return dt;
    }""",
        gif,
    )
    page.dispatch_event(".drop[data-field='tactile']", "drop", {"dataTransfer": transfer})
    page.wait_for_selector("#predict:enabled", timeout=WAIT_MS)
    assert "press.gif" in page.inner_text(".drop[data-field='tactile'] .drop-name")
    page.click("#predict")
    page.wait_for_selector("#error:not([hidden])", timeout=WAIT_MS)
    message = page.inner_text("#error")
    assert message.startswith("400 unsupported_image:"), message
    assert "GIF" in message


def test_the_stats_chart_follows_the_traffic(shared_server: ServerProcess, offline: Offline) -> None:
    page = offline.page
    page.goto(f"{shared_server.url}/")
    page.wait_for_function(
        "() => Number(document.querySelector('#throughput-chart').dataset.points) >= 2", timeout=WAIT_MS
    )
    before = int(page.get_attribute("#throughput-chart", "data-points") or 0)
    with VitapesClient(shared_server.url) as client:
        for _ in range(4):
            client.predict(*_example("taxim-press-7"))
        pairs_10s = client.stats()["throughput"]["last_10s"]["pairs_per_s"]
    assert pairs_10s > 0
    # The newest point of the chart shows the traffic just sent; the latency chart has points too.
    page.wait_for_function(
        f"""() => {{
        const chart = document.querySelector('#throughput-chart').dataset;
        return Number(chart.points) >= {before + 2} && Number(chart.last) > 0;
    }}""",
        timeout=WAIT_MS,
    )
    points = int(page.get_attribute("#latency-chart", "data-points") or 0)
    assert points >= 2
    assert float(page.get_attribute("#latency-chart", "data-last") or 0) > 0
    assert float(page.inner_text("#stats-now .stat-value")) > 0


def test_docs_and_redoc_render_every_operation_offline(shared_server: ServerProcess, offline: Offline) -> None:
    spec = json.loads((ROOT / "openapi.json").read_text())
    operations = sum(1 for item in spec["paths"].values() for method in item if method in ("get", "post", "delete"))
    page = offline.page
    page.goto(f"{shared_server.url}/docs")
    page.wait_for_selector(".opblock", timeout=WAIT_MS)
    assert page.locator(".opblock").count() == operations
    assert page.locator(".opblock-summary-path", has_text="/predict").count() == 1
    page.goto(f"{shared_server.url}/redoc")
    page.wait_for_selector("[data-section-id^='operation/']", state="attached", timeout=WAIT_MS)
    assert page.locator("[data-section-id^='operation/']").count() == operations
    assert page.title().endswith("ReDoc")


def test_a_six_channel_bundle_asks_for_the_second_tactile_image(shared_server: ServerProcess, offline: Offline) -> None:
    """/model as a 6-channel bundle would answer it: the page asks for `tactile_b` and sends it."""
    page = offline.page
    model = httpx.get(f"{shared_server.url}/model", timeout=10).json()
    model["architecture"]["tactile_channels"] = 6
    page.route(f"{shared_server.url}/model", lambda route: route.fulfill(json=model))
    sent: list[bytes] = []

    def capture(route: Any) -> None:
        sent.append(route.request.post_data_buffer or b"")
        route.fulfill(status=400, json={"error": {"code": "bad_image", "message": "captured by the test"}})

    page.route(f"{shared_server.url}/predict", capture)
    page.goto(f"{shared_server.url}/")
    page.wait_for_selector(".drop[data-field='tactile_b']:not([hidden])", timeout=WAIT_MS)
    visual, tactile = _example("taxim-press-3")
    page.set_input_files(".drop[data-field='visual'] input[type=file]", str(visual))
    page.set_input_files(".drop[data-field='tactile'] input[type=file]", str(tactile))
    assert page.is_disabled("#predict")  # the second tactile image is still missing
    page.set_input_files(".drop[data-field='tactile_b'] input[type=file]", str(tactile))
    page.click("#predict")
    page.wait_for_selector("#error:not([hidden])", timeout=WAIT_MS)
    assert len(sent) == 1
    for field in ("visual", "tactile", "tactile_b"):
        assert f'name="{field}"'.encode() in sent[0], field


def test_the_page_chooses_among_the_models_served(start_server: Callable[..., ServerProcess], offline: Offline) -> None:
    """A server of the shipped repository: the page lists its models, and the grasp model asks for
    the second jaw's image."""
    server = start_server(
        VITAPES_MODEL_DIR=None,
        VITAPES_MODEL_REPOSITORY=str(ROOT / "models"),
        VITAPES_RUNTIME="onnxruntime",
        VITAPES_PRECISION="fp32",
    )
    page = offline.page
    page.goto(f"{server.url}/")
    page.wait_for_selector("#model-select option[value='vitapes-grasp-synth']", state="attached", timeout=WAIT_MS)
    options = page.eval_on_selector_all("#model-select option", "os => os.map(o => [o.value, o.textContent])")
    assert options[0][0] == ""
    assert options[0][1].startswith("vitapes-tag-synth")
    assert options[0][1].endswith("(default)")
    assert page.is_hidden(".drop[data-field='tactile_b']")
    page.select_option("#model-select", "vitapes-grasp-synth")
    page.wait_for_selector(".drop[data-field='tactile_b']:not([hidden])", timeout=WAIT_MS)
    assert "vitapes-grasp-synth" in page.inner_text("#model")
    assert not offline.errors
    assert not offline.outside


def test_a_server_that_needs_a_key_for_everything_asks_for_it(
    start_server: Callable[..., ServerProcess], offline: Offline
) -> None:
    server = start_server(VITAPES_API_KEY="page-key-5d1e8a3c70b9", VITAPES_API_KEY_SCOPE="all")
    page = offline.page
    page.goto(f"{server.url}/")
    page.wait_for_selector("#key-box", state="visible", timeout=WAIT_MS)
    assert "needs an API key" in page.inner_text("#key-message")
    page.fill("#api-key", "a-wrong-key")
    page.click("#use-key")
    page.wait_for_selector("#key-message:has-text('wrong')", timeout=WAIT_MS)  # the CSP forbids eval
    page.fill("#api-key", "page-key-5d1e8a3c70b9")
    page.press("#api-key", "Enter")
    page.wait_for_selector("#model:has-text('vitapes-tag-synth')", timeout=WAIT_MS)
    page.wait_for_selector("#example option[value='2']", state="attached", timeout=WAIT_MS)
    page.select_option("#example", label="synth-glass (Glass)")
    page.click("#use-example")
    page.wait_for_selector(".drop[data-field='tactile'].filled", timeout=WAIT_MS)
    with page.expect_request(f"{server.url}/predict") as request:
        page.click("#predict")
    assert request.value.headers["authorization"] == "Bearer page-key-5d1e8a3c70b9"
    page.wait_for_selector(".head[data-head='category'] .bar", timeout=WAIT_MS)
    assert page.is_hidden("#error")
