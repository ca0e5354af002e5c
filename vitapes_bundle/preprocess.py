"""Image decoding and preprocessing: the one implementation shared by training and serving.

Pipeline: bytes -> sniff format -> read the declared size from the header (Pillow's lazy open;
limits are enforced before any full decode, so a decompression bomb costs nothing) -> cv2 decode -> 8-bit RGB ->
resize (cv2.INTER_AREA, what training uses) -> float32 CHW scaled to [0, 1] and normalised by the manifest's
mean/std.

A bundle whose manifest says `preprocess.decode: "jpeg-dct-scaled"` (and carries the passing check
that `python -m model_export decode-check` measured) has a JPEG at least twice its input size in
both axes decoded at 1/2, 1/4 or 1/8 scale inside libjpeg's DCT, the smallest that still covers the
input, before the same resize: a 640x480 GelSight frame for a 224x224 input then takes 2.3 ms to
decode and resize instead of 3.8 (`python -m bench.decode`). The default, "full", decodes every pixel.
Likewise `preprocess.resize: "cv2.INTER_LINEAR"` (checked by the same command) resizes bilinearly:
0.2 ms instead of 1.0 ms for a 320x240 frame to 224x224, where INTER_AREA's fractional-ratio path is slow.

A spec with a `reference` (a tactile sensor's no-contact frame, decoded and resized the same way)
normalises the difference frame - reference instead of the frame: what remains is the contact's
signal, without the sensor's own background (gel colour, illumination, vignette). The manifest's
`preprocess.tactile_reference` says so, and which sensors' frames the bundle holds (vitapes_bundle/sensors.py).
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field

import cv2
import numpy as np
from PIL import Image

from vitapes_bundle.errors import BadImage, ImageTooLarge, NotPrepared, UnsupportedImage


@dataclass(frozen=True)
class InputSpec:
    """How one modality is preprocessed, as the bundle manifest says."""

    size: tuple[int, int]  # (height, width) fed to the model
    mean: tuple[float, float, float]  # per RGB channel, on [0, 1]-scaled pixels
    std: tuple[float, float, float]
    decode: str = "full"  # or "jpeg-dct-scaled" (module docstring): the manifest's preprocess.decode
    resize: str = "cv2.INTER_AREA"  # or "cv2.INTER_LINEAR" (module docstring): preprocess.resize
    # (H, W, 3) uint8 no-contact frame at `size`, subtracted before normalising (module docstring);
    # mean and std then describe the difference on the [0, 1] scale.
    reference: np.ndarray | None = field(default=None, compare=False, repr=False)

    @property
    def decode_fit(self) -> tuple[int, int] | None:
        """What `decode_image` may scale a JPEG down to: the input size, or None (full decoding)."""
        return self.size if self.decode == "jpeg-dct-scaled" else None

    def with_reference(self, reference: np.ndarray | None) -> InputSpec:
        """This spec subtracting `reference` (checked to be (H, W, 3) uint8 at `size`), or not (None)."""
        if reference is not None and (reference.dtype != np.uint8 or reference.shape != (*self.size, 3)):
            raise ValueError(
                f"a reference frame must be {self.size[0]}x{self.size[1]}x3 uint8, "
                f"not {reference.shape} {reference.dtype}"
            )
        return InputSpec(self.size, self.mean, self.std, self.decode, self.resize, reference)

    def describe(self) -> dict[str, object]:
        """The JSON-able fields (the reference frame is kept as a file, not inline)."""
        return {
            "size": list(self.size),
            "mean": list(self.mean),
            "std": list(self.std),
            "decode": self.decode,
            "resize": self.resize,
        }


DECODES = ("full", "jpeg-dct-scaled")
RESIZES = {"cv2.INTER_AREA": cv2.INTER_AREA, "cv2.INTER_LINEAR": cv2.INTER_LINEAR}  # the manifest's names
# libjpeg's scaled decodes, largest reduction first. IMREAD_REDUCED_* implies IMREAD_COLOR, which
# would rotate by the EXIF orientation; the full decode (IMREAD_UNCHANGED) does not, nor may these.
_REDUCED_READS = {
    factor: flag | cv2.IMREAD_IGNORE_ORIENTATION
    for factor, flag in (
        (8, cv2.IMREAD_REDUCED_COLOR_8),
        (4, cv2.IMREAD_REDUCED_COLOR_4),
        (2, cv2.IMREAD_REDUCED_COLOR_2),
    )
}


@dataclass(frozen=True)
class ImageLimits:
    """The size limits of one image (VITAPES_MAX_IMAGE_BYTES, VITAPES_MAX_IMAGE_PIXELS), checked
    here for every form an image arrives in: encoded bytes, base64, a file part, a raw frame."""

    max_bytes: int = 10 * 1024 * 1024
    max_pixels: int = 40_000_000

    def check_bytes(self, nbytes: int, where: str = "", qualifier: str = "") -> None:
        """ImageTooLarge for an encoded image of `nbytes`; `qualifier` ("about ", "at least ") says
        when that is an estimate from base64's length or a read that stopped at the limit."""
        if nbytes > self.max_bytes:
            raise ImageTooLarge(f"{_at(where)}image is {qualifier}{nbytes} bytes; the limit is {self.max_bytes} bytes")

    def check_pixels(self, width: int, height: int, where: str = "", what: str = "a frame of") -> None:
        """ImageTooLarge for an image of width x height (declared by its header, or a raw frame's shape)."""
        if width * height > self.max_pixels:
            raise ImageTooLarge(
                f"{_at(where)}{what} {width}x{height} = {width * height} pixels; the limit is {self.max_pixels} pixels"
            )


def _at(where: str) -> str:
    return f"{where}: " if where else ""


def sniff_format(data: bytes) -> str:
    """Name the container format from its magic bytes; refuse what cv2 should not be asked to parse."""
    if data[:3] == b"\xff\xd8\xff":
        return "jpeg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "webp"
    if data[:2] == b"BM":
        return "bmp"
    if data[:6] in (b"GIF87a", b"GIF89a"):
        raise UnsupportedImage("GIF images are not supported; send JPEG, PNG, WebP or BMP")
    if data[:4] in (b"II*\x00", b"MM\x00*"):
        raise UnsupportedImage("TIFF images are not supported; send JPEG, PNG, WebP or BMP")
    head = data[:256].lstrip().lower()
    if head.startswith((b"<?xml", b"<svg")):
        raise UnsupportedImage("SVG images are not supported; send JPEG, PNG, WebP or BMP")
    raise BadImage("the bytes are not an image: expected JPEG, PNG, WebP or BMP")


# Pillow's names of the formats sniff_format() lets through.
_PIL_FORMATS = {"jpeg": "JPEG", "png": "PNG", "webp": "WEBP", "bmp": "BMP"}


def declared_size(data: bytes, fmt: str) -> tuple[int, int]:
    """(width, height) as the file's header declares them: Pillow's lazy open reads the header and
    decodes no pixels. Pillow's own decompression-bomb guard (far above VITAPES_MAX_IMAGE_PIXELS
    by default) counts as too large too."""
    try:
        with Image.open(io.BytesIO(data), formats=[_PIL_FORMATS[fmt]]) as img:
            width, height = img.size
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as exc:
        raise ImageTooLarge(f"{fmt} image: {exc}") from None
    except Exception as exc:  # Pillow raises OSError, SyntaxError, ValueError, struct.error... on bad headers
        raise BadImage(f"corrupt or truncated {fmt} header ({type(exc).__name__})") from None
    return int(width), int(height)


def _to_rgb8(img: np.ndarray) -> np.ndarray:
    """Any cv2 decode (grey, BGR, BGRA; 8 or 16 bit) -> (H, W, 3) uint8 RGB."""
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)  # keep the top 8 bits: exact for 8-bit-in-16 files
    elif img.dtype != np.uint8:
        raise UnsupportedImage(f"unsupported pixel type {img.dtype}; send 8- or 16-bit images")
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    channels = img.shape[2]
    if channels == 1:
        return cv2.cvtColor(img[:, :, 0], cv2.COLOR_GRAY2RGB)
    if channels == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)  # alpha dropped: sensors have no transparency
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def dct_reduction(width: int, height: int, fit: tuple[int, int]) -> int:
    """The largest of 8, 4, 2 (else 1) by which a (width, height) JPEG can shrink in the DCT and still
    cover `fit` (height, width) in both axes, so the resize after it only ever shrinks."""
    for factor in _REDUCED_READS:
        if width >= factor * fit[1] and height >= factor * fit[0]:
            return factor
    return 1


def decode_image(data: bytes, limits: ImageLimits | None = None, fit: tuple[int, int] | None = None) -> np.ndarray:
    """Encoded bytes -> (H, W, 3) uint8 RGB. Raises BadImage, UnsupportedImage or ImageTooLarge.

    fit: (height, width) the image will be resized to; given, a large JPEG is decoded at reduced
    DCT scale (`dct_reduction`) instead of at full size."""
    limits = limits or ImageLimits()
    if not data:
        raise BadImage("the image is empty (0 bytes)")
    limits.check_bytes(len(data))
    fmt = sniff_format(data)
    width, height = declared_size(data, fmt)
    if width <= 0 or height <= 0:
        raise BadImage(f"{fmt} header declares an empty image ({width}x{height})")
    limits.check_pixels(width, height, what=f"{fmt} declares")
    flags = cv2.IMREAD_UNCHANGED
    if fit is not None and fmt == "jpeg":
        flags = _REDUCED_READS.get(dct_reduction(width, height, fit), flags)
    try:
        img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    except cv2.error:
        img = None  # OpenCV raises on some pathological files instead of returning None
    if img is None or img.size == 0:
        raise BadImage(f"could not decode the {fmt} image: the file is corrupt or truncated")
    if _looks_truncated(data, fmt):
        raise BadImage("truncated JPEG: the end-of-image marker is missing")
    return _to_rgb8(img)


def _looks_truncated(data: bytes, fmt: str) -> bool:
    # libjpeg pads a cut-off stream with grey and reports success; the missing EOI marker is the tell.
    return fmt == "jpeg" and b"\xff\xd9" not in data[-16:]


def resize_rgb(img: np.ndarray, size: tuple[int, int], method: str = "cv2.INTER_AREA") -> np.ndarray:
    """(H, W, 3) uint8 -> (size[0], size[1], 3) uint8 by `method`, one of RESIZES (the manifest's resize)."""
    height, width = size
    if img.shape[:2] == (height, width):
        return img
    return cv2.resize(img, (width, height), interpolation=RESIZES[method])


def normalise(img: np.ndarray, spec: InputSpec) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (3, H, W) float32: x / 255, then (x - mean) / std per channel."""
    out: np.ndarray = normalise_batch(img[None], spec)[0]
    return out


def check_prepared(data: bytes, spec: InputSpec) -> None:
    """NotPrepared unless `data` is what a client that prepares its frames sends: an 8-bit PNG at
    `spec.size`, made by `prepare_png`. Read from the header alone, before anything is decoded."""
    fmt = sniff_format(data)
    want = f"{spec.size[0]}x{spec.size[1]} (height x width) 8-bit PNG, the model's input size (GET /model: inputs)"
    if fmt != "png":
        raise NotPrepared(f"a prepared frame is a {want}; this one is {fmt.upper()}")
    width, height = declared_size(data, fmt)
    depth = data[24]  # IHDR: the signature (8), length and type (8), width and height (8), bit depth
    if (height, width) != spec.size or depth != 8:
        raise NotPrepared(f"a prepared frame is a {want}; this one is {height}x{width} {depth}-bit")


# zlib level 1 with the Sub filter: about the size of OpenCV's default PNG (72 against 70 kB for a
# 224x224 frame) and as quick to decode (a prepared pair decodes in 1.9 ms on a Zen 5: `python -m
# bench.decode --images out/frames-prepared`, docs/performance.md). Stored (level 0) decodes about a
# third faster but doubles the bytes, which a client across a network pays for.
_PREPARED_PNG = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB]


def prepare_png(data: bytes, spec: InputSpec, limits: ImageLimits | None = None) -> bytes:
    """Encoded bytes -> the PNG a preparing client sends: decoded and resized as `spec` declares
    (`load_rgb`, the server's own code), at the model's input size. Lossless, so the server computes
    on exactly the pixels it would have made itself, without decoding the full frame or resizing."""
    bgr = cv2.cvtColor(load_rgb(data, spec, limits), cv2.COLOR_RGB2BGR)
    ok, png = cv2.imencode(".png", bgr, _PREPARED_PNG)
    if not ok:
        raise BadImage("could not encode the prepared frame as PNG")
    return png.tobytes()


def load_rgb(data: bytes, spec: InputSpec, limits: ImageLimits | None = None) -> np.ndarray:
    """Encoded bytes -> (H, W, 3) uint8 RGB at `spec.size`, decoded and resized as `spec` says."""
    return resize_rgb(decode_image(data, limits, spec.decode_fit), spec.size, spec.resize)


def preprocess_image(data: bytes, spec: InputSpec, limits: ImageLimits | None = None) -> np.ndarray:
    """Encoded bytes -> model-ready (3, H, W) float32 tensor, decoded and resized as `spec` says."""
    return normalise(load_rgb(data, spec, limits), spec)


def preprocess_frame(rgb: np.ndarray, spec: InputSpec) -> np.ndarray:
    """A decoded (H, W, 3) uint8 RGB frame (a v2 request's raw input) -> the (3, H, W) float32 tensor
    that `preprocess_image` makes of an encoded image with the same pixels."""
    return normalise(resize_rgb(rgb, spec.size, spec.resize), spec)


def normalise_batch(imgs: np.ndarray, spec: InputSpec) -> np.ndarray:
    """(B, H, W, 3) uint8 RGB -> (B, 3, H, W) float32; the batched form of `normalise`.

    (x / 255 - mean) / std as one multiply-add per pixel, x * 1/(255 std) + (-mean/std), written
    straight into the channel-first output: 6x faster than the literal form, within 2e-6 of it.
    With a reference frame, x is the signed difference imgs - reference."""
    std = np.asarray(spec.std, np.float64)
    scale = (1.0 / (255.0 * std)).astype(np.float32).reshape(1, 3, 1, 1)
    shift = (-np.asarray(spec.mean, np.float64) / std).astype(np.float32).reshape(1, 3, 1, 1)
    if spec.reference is not None:
        imgs = imgs.astype(np.int16) - spec.reference.astype(np.int16)
    chw = imgs.transpose(0, 3, 1, 2)
    out = np.empty(chw.shape, np.float32)
    np.multiply(chw, scale, out=out)
    out += shift
    return out
