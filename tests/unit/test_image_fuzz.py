"""Mutated real image files through the decoder path: every outcome is a tensor or a client error
(a DomainError the API answers with a 4xx), never another exception and never a 5xx.

The seeds are real files: a synthetic camera JPEG and genuine GelSight frames (taxim's) as PNG,
JPEG, WebP and BMP. Mutations flip, overwrite, insert and cut bytes, biased towards the headers
where the size readers and the decoders branch. A few tens of them also go through the app over
ASGI, as multipart uploads: 200 or a 4xx with an error body."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from starlette.testclient import TestClient

from service.errors import DomainError, answer_of
from tests.helpers import encode
from vitapes_bundle.preprocess import ImageLimits, InputSpec, preprocess_image

SPEC = InputSpec(size=(224, 224), mean=(0.5, 0.5, 0.5), std=(0.25, 0.25, 0.25))
LIMITS = ImageLimits(max_bytes=2 * 1024 * 1024, max_pixels=4_000_000)


@pytest.fixture(scope="module")
def seeds(synth_dir: Path, gelsight_frames: np.ndarray) -> list[bytes]:
    frame = gelsight_frames[3][::2, ::2]  # 240x320: keeps each decode short
    return [
        next(synth_dir.glob("*/video_frame/*.jpg")).read_bytes(),
        encode(frame, ".png"),
        encode(frame, ".jpg"),
        encode(frame, ".webp"),
        encode(frame, ".bmp"),
    ]


@st.composite
def mutation(draw: st.DrawFn, n: int) -> tuple[int, list[tuple[str, int, bytes]]]:
    """Which seed, and a few edits: (kind, position, bytes); positions mostly within the header."""
    index = draw(st.integers(0, n - 1))
    near_head = st.integers(0, 96)
    anywhere = st.floats(0, 1)
    edits = draw(
        st.lists(
            st.tuples(
                st.sampled_from(["flip", "set", "insert", "cut"]),
                st.one_of(near_head, anywhere.map(lambda f: -1 - int(f * 1e9))),
                st.binary(min_size=1, max_size=8),
            ),
            min_size=1,
            max_size=4,
        )
    )
    return index, edits


def apply(data: bytes, edits: list[tuple[str, int, bytes]]) -> bytes:
    buf = bytearray(data)
    for kind, pos, chunk in edits:
        at = pos if pos >= 0 else (-1 - pos) % max(1, len(buf))
        at = min(at, len(buf))
        if kind == "flip" and at < len(buf):
            buf[at] ^= chunk[0] or 0xFF
        elif kind == "set":
            buf[at : at + len(chunk)] = chunk
        elif kind == "insert":
            buf[at:at] = chunk
        else:
            del buf[at:]
    return bytes(buf)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_mutated_images_give_a_tensor_or_a_client_error(seeds: list[bytes], data: st.DataObject) -> None:
    index, edits = data.draw(mutation(len(seeds)))
    mutated = apply(seeds[index], edits)
    try:
        tensor = preprocess_image(mutated, SPEC, LIMITS)
    except DomainError as exc:
        refused: DomainError | None = exc
    else:
        refused = None
    if refused is not None:
        status = answer_of(refused).http
        assert 400 <= status < 500, f"{type(refused).__name__} ({status}) for a bad image: {refused.message}"
        assert refused.message
        return
    assert tensor.shape == (3, 224, 224)
    assert tensor.dtype == np.float32
    assert np.isfinite(tensor).all()


def test_the_seeds_themselves_decode(seeds: list[bytes]) -> None:
    for seed in seeds:
        assert preprocess_image(seed, SPEC, LIMITS).shape == (3, 224, 224)


@pytest.fixture(scope="module")
def http_client(tiny_bundle: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    """The real app over ASGI (lifespan, batcher, engine), shared by the examples below."""
    from service.app import create_app
    from service.settings import Settings

    config = Settings(
        model_dir=tiny_bundle,
        data_dir=tmp_path_factory.mktemp("var"),
        max_image_bytes=LIMITS.max_bytes,
        max_image_pixels=LIMITS.max_pixels,
    )
    with TestClient(create_app(config), raise_server_exceptions=False) as client:
        yield client


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_mutated_images_over_http_get_200_or_a_4xx(
    http_client: TestClient, seeds: list[bytes], data: st.DataObject
) -> None:
    index, edits = data.draw(mutation(len(seeds)))
    mutated = apply(seeds[index], edits)
    files = {"visual": ("v", mutated), "tactile": ("t", seeds[1])}
    r = http_client.post("/predict", files=files)
    assert r.status_code == 200 or 400 <= r.status_code < 500, r.text
    if r.status_code != 200:
        assert set(r.json()) == {"error"}
        assert "Traceback" not in r.text
