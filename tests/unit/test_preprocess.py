"""Decoding and preprocessing: formats, bit depths, channels, limits, hostile files."""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np
import pytest

from service.errors import BadImage, ImageTooLarge, UnsupportedImage
from tests.helpers import encode
from vitapes_bundle.preprocess import (
    ImageLimits,
    InputSpec,
    dct_reduction,
    declared_size,
    decode_image,
    load_rgb,
    normalise,
    normalise_batch,
    preprocess_image,
    sniff_format,
)

SPEC = InputSpec((224, 224), (0.5, 0.4, 0.3), (0.2, 0.25, 0.3))


@pytest.fixture(scope="module")
def rgb() -> np.ndarray:
    rng = np.random.default_rng(0)
    return (rng.random((48, 64, 3)) * 255).astype(np.uint8)


@pytest.mark.parametrize("ext", [".jpg", ".png", ".webp", ".bmp"])
def test_supported_formats_decode_to_rgb(rgb: np.ndarray, ext: str) -> None:
    data = encode(rgb[:, :, ::-1], ext)  # cv2 writes BGR
    out = decode_image(data)
    assert out.shape == (48, 64, 3)
    assert out.dtype == np.uint8
    assert declared_size(data, sniff_format(data)) == (64, 48)
    if ext in (".png", ".bmp"):  # lossless: exact RGB back
        np.testing.assert_array_equal(out, rgb)


def test_webp_lossless_and_lossy_headers(rgb: np.ndarray) -> None:
    lossless = encode(rgb, ".webp", IMWRITE_WEBP_QUALITY=101)
    assert declared_size(lossless, "webp") == (64, 48)
    assert decode_image(lossless).shape == (48, 64, 3)


def test_sixteen_bit_grey_and_alpha(rgb: np.ndarray) -> None:
    deep = (rgb.astype(np.uint16) * 257)[:, :, ::-1]
    np.testing.assert_array_equal(decode_image(encode(deep, ".png")), rgb)
    grey = rgb[:, :, 0]
    out = decode_image(encode(grey, ".png"))
    assert out.shape == (48, 64, 3)
    assert (out[:, :, 0] == grey).all()
    assert (out[:, :, 2] == grey).all()
    bgra = np.dstack([rgb[:, :, ::-1], np.full((48, 64), 128, np.uint8)])
    np.testing.assert_array_equal(decode_image(encode(bgra, ".png")), rgb)


def test_genuine_gelsight_frame_round_trip(gelsight_frames: np.ndarray) -> None:
    frame = gelsight_frames[5]  # stored BGR, as the sensor's files are
    out = decode_image(encode(frame, ".png"))
    np.testing.assert_array_equal(out, frame[:, :, ::-1])
    x = preprocess_image(encode(frame, ".jpg"), SPEC)
    assert x.shape == (3, 224, 224)
    assert x.dtype == np.float32
    assert np.isfinite(x).all()


def test_normalise_matches_the_manifest_formula(rgb: np.ndarray) -> None:
    x = normalise(rgb, SPEC)
    expect = (rgb[:, :, 1].astype(np.float32) / 255 - 0.4) / 0.25
    np.testing.assert_allclose(x[1], expect, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(normalise_batch(rgb[None], SPEC)[0], x)


def test_empty_and_garbage_bytes() -> None:
    with pytest.raises(BadImage, match="empty"):
        decode_image(b"")
    with pytest.raises(BadImage, match="not an image"):
        decode_image(b"hello, this is text")


def test_truncated_jpeg(rgb: np.ndarray) -> None:
    data = encode(rgb, ".jpg")
    with pytest.raises(BadImage, match="truncated"):
        decode_image(data[: len(data) // 2])
    with pytest.raises(BadImage):
        decode_image(data[:40])


@pytest.mark.parametrize(
    ("data", "name"),
    [
        (b"GIF89a\x01\x00\x01\x00\x00\x00\x00;", "GIF"),
        (b"II*\x00\x08\x00\x00\x00" + b"\x00" * 16, "TIFF"),
        (b'<?xml version="1.0"?><svg xmlns="http://www.w3.org/2000/svg"/>', "SVG"),
        (b'<svg width="10" height="10"></svg>', "SVG"),
    ],
)
def test_unsupported_formats_are_named(data: bytes, name: str) -> None:
    with pytest.raises(UnsupportedImage, match=name):
        decode_image(data)


def test_byte_limit(rgb: np.ndarray) -> None:
    data = encode(rgb, ".png")
    with pytest.raises(ImageTooLarge, match="bytes"):
        decode_image(data, ImageLimits(max_bytes=len(data) - 1))


def png_bomb(width: int, height: int) -> bytes:
    """A few-KB PNG whose header declares width x height grey pixels (all zeros, deflated)."""

    def chunk(kind: bytes, payload: bytes) -> bytes:
        return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    compressor = zlib.compressobj(9)
    row = b"\x00" * (width + 1)
    body = b"".join(compressor.compress(row) for _ in range(200)) + compressor.flush()
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", body) + chunk(b"IEND", b"")


def test_decompression_bomb_is_refused_before_decoding() -> None:
    bomb = png_bomb(30000, 30000)
    assert len(bomb) < 64 * 1024
    with pytest.raises(ImageTooLarge, match="900000000 pixels"):  # Pillow's own guard answers first
        decode_image(bomb)
    with pytest.raises(ImageTooLarge, match="6000x6000"):
        decode_image(png_bomb(6000, 6000), ImageLimits(max_pixels=1_000_000))


def test_jpeg_header_size_without_decoding(rgb: np.ndarray) -> None:
    big = cv2.resize(rgb, (1000, 700))
    data = encode(big, ".jpg")
    assert declared_size(data, "jpeg") == (1000, 700)
    with pytest.raises(ImageTooLarge, match="1000x700"):
        decode_image(data, ImageLimits(max_pixels=500_000))


@pytest.mark.parametrize(
    ("size", "fit", "factor"),
    [
        ((640, 480), (224, 224), 2),  # a GelSight frame for the default model
        ((640, 480), (64, 64), 4),
        ((4000, 3000), (224, 224), 8),
        ((320, 240), (224, 224), 1),  # the camera frame: already close to the input
        ((640, 200), (224, 224), 1),  # one axis too short
    ],
)
def test_dct_reduction_never_goes_below_the_input(size: tuple[int, int], fit: tuple[int, int], factor: int) -> None:
    assert dct_reduction(*size, fit) == factor


def test_scaled_decoding_is_close_to_full_decoding_of_a_genuine_frame(gelsight_frames: np.ndarray) -> None:
    frame = gelsight_frames[3]  # 480x640 RGB
    jpeg = encode(frame[:, :, ::-1], ".jpg", IMWRITE_JPEG_QUALITY=95)
    reduced = decode_image(jpeg, fit=(224, 224))
    assert reduced.shape == (240, 320, 3)
    full = decode_image(jpeg)
    assert full.shape == (480, 640, 3)
    scaled_spec = InputSpec(SPEC.size, SPEC.mean, SPEC.std, "jpeg-dct-scaled")
    a, b = preprocess_image(jpeg, SPEC), preprocess_image(jpeg, scaled_spec)
    assert a.shape == b.shape == (3, 224, 224)
    pixel_error = np.abs(a - b) * np.asarray(SPEC.std, np.float32)[:, None, None] * 255  # back to 0-255 levels
    assert 0 < pixel_error.mean() < 1.5  # not the same decode, but within a grey level on average
    png = encode(frame[:, :, ::-1], ".png")
    assert decode_image(png, fit=(224, 224)).shape == (480, 640, 3)  # only JPEG scales in its DCT


def test_bilinear_resize_is_close_to_area_on_a_genuine_frame(gelsight_frames: np.ndarray) -> None:
    frame = gelsight_frames[3]  # 480x640 RGB
    png = encode(frame[:, :, ::-1], ".png")
    linear = InputSpec(SPEC.size, SPEC.mean, SPEC.std, resize="cv2.INTER_LINEAR")
    area, bilinear = load_rgb(png, SPEC), load_rgb(png, linear)
    assert area.shape == bilinear.shape == (224, 224, 3)
    error = np.abs(area.astype(np.int16) - bilinear.astype(np.int16))
    assert 0 < error.mean() < 3  # another filter (so not the same pixels), within a few grey levels
    assert load_rgb(encode(area[:, :, ::-1], ".png"), linear).tobytes() == area.tobytes()  # at size: no resize
