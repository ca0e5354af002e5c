"""The example pairs at another frame size, for bench.saturation and bench.decode's `--images`.

A camera's JPEG and a GelSight's PNG arrive at the sensor's size (640x480 is common), and a client
that prepared its frames sends them at the model's input size (224x224); examples/ holds 320x240.
This writes every example pair at WIDTHxHEIGHT (cv2.INTER_AREA down, INTER_CUBIC up), the visual
frame as JPEG (quality 90) and the tactile one as PNG (OpenCV's default compression), as
`<out>/<pair>/{visual.jpg,tactile.png}`. With `--prepared BUNDLE` it writes both frames as a
client that prepares them would send them (docs/api.md): decoded and resized as the bundle declares
(vitapes_bundle.preprocess.load_rgb, the server's code), at its input size, as PNG.

    python -m bench.frames --size 640x480 --out out/frames-640x480
    python -m bench.frames --prepared models/vitapes-tag-synth --out out/frames-prepared
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from bench.payloads import EXAMPLES
from vitapes_bundle.bundle import load_bundle
from vitapes_bundle.preprocess import InputSpec, load_rgb


def resized(path: Path, width: int, height: int) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise SystemExit(f"{path}: not an image OpenCV can read")
    grow = width > img.shape[1] or height > img.shape[0]
    return cv2.resize(img, (width, height), interpolation=cv2.INTER_CUBIC if grow else cv2.INTER_AREA)


def prepared(path: Path, spec: InputSpec) -> np.ndarray:
    """The frame at the model's input size, as the server would make it; BGR, for cv2.imwrite."""
    return cv2.cvtColor(load_rgb(path.read_bytes(), spec), cv2.COLOR_RGB2BGR)


def write_pairs(source: Path, out: Path, size: tuple[int, int] | None, bundle: Path | None = None) -> int:
    """Every `<pair>/visual.jpg` + `<pair>/tactile.png` of `source` into `out`, resized to `size`
    (width, height) or prepared for `bundle`; -> the number of pairs."""
    specs = None
    if bundle is not None:
        loaded = load_bundle(bundle)
        specs = (loaded.visual_spec, loaded.tactile_spec)
    count = 0
    for visual in sorted(source.glob("*/visual.jpg")):
        tactile = visual.parent / "tactile.png"
        if not tactile.exists():
            continue
        folder = out / visual.parent.name
        folder.mkdir(parents=True, exist_ok=True)
        if specs is not None:
            cv2.imwrite(str(folder / "visual.png"), prepared(visual, specs[0]))
            cv2.imwrite(str(folder / "tactile.png"), prepared(tactile, specs[1]))
        else:
            assert size is not None
            frame = resized(visual, *size)
            cv2.imwrite(str(folder / "visual.jpg"), frame, [cv2.IMWRITE_JPEG_QUALITY, 90])
            cv2.imwrite(str(folder / "tactile.png"), resized(tactile, *size))
        count += 1
    return count


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m bench.frames", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    how = p.add_mutually_exclusive_group(required=True)
    how.add_argument("--size", help="WIDTHxHEIGHT, e.g. 640x480")
    how.add_argument("--prepared", metavar="BUNDLE", help="at BUNDLE's input size, as a preparing client sends them")
    p.add_argument("--images", default=str(EXAMPLES), help="folder of <pair>/{visual.jpg,tactile.png}")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    size = None
    if args.size is not None:
        parts = args.size.lower().split("x")
        if len(parts) != 2 or not all(v.isdigit() and int(v) >= 1 for v in parts):
            p.error(f"--size must be WIDTHxHEIGHT, both at least 1, e.g. 640x480, not {args.size!r}")
        size = (int(parts[0]), int(parts[1]))
    count = write_pairs(Path(args.images), Path(args.out), size, Path(args.prepared) if args.prepared else None)
    if count == 0:
        p.error(f"{args.images} holds no <pair>/visual.jpg with tactile.png")
    sys.stdout.write(f"{count} pairs ({args.size or 'prepared for ' + args.prepared}) in {args.out}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
