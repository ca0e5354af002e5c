"""What the service's preprocessing costs per image, on one core: decode, resize, normalise.

The work the service does outside the engine for every pair (vitapes_bundle.preprocess, exactly as
served: one OpenCV thread per decoding thread), timed stage by stage over real image pairs.

    python -m bench.decode --images data/eval_gelsight --bundle models/vitapes-tag-synth \
        [--decode full] [--resize cv2.INTER_AREA]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from bench.payloads import EXAMPLES, find_pairs
from vitapes_bundle.bundle import load_bundle
from vitapes_bundle.preprocess import DECODES, RESIZES, InputSpec, decode_image, normalise, resize_rgb


def _median_ms(fn: Callable[[Any], Any], items: list[Any], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        for item in items:
            start = time.perf_counter()
            fn(item)
            times.append(time.perf_counter() - start)
    return round(float(np.median(times)) * 1000, 3)


def stages(images: list[bytes], spec: InputSpec, repeats: int) -> dict[str, Any]:
    """Per stage, as the bundle's `preprocess` says (a scaled JPEG decode yields a smaller image)."""
    fit = spec.decode_fit
    decoded = [decode_image(b, fit=fit) for b in images]
    resized = [resize_rgb(img, spec.size, spec.resize) for img in decoded]
    return {
        "decode": spec.decode,
        "resize": spec.resize,
        "size": list(decoded[0].shape[:2]),
        "decode_ms": _median_ms(lambda b: decode_image(b, fit=fit), images, repeats),
        "resize_ms": _median_ms(lambda img: resize_rgb(img, spec.size, spec.resize), decoded, repeats),
        "normalise_ms": _median_ms(lambda img: normalise(img, spec), resized, repeats),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m bench.decode", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--images", default=None, help="folder of pairs (default: examples/)")
    p.add_argument("--bundle", default="models/vitapes-tag-synth")
    p.add_argument("--pairs", type=int, default=40)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--decode", choices=DECODES, help="override the bundle's preprocess.decode")
    p.add_argument("--resize", choices=sorted(RESIZES), help="override the bundle's preprocess.resize")
    args = p.parse_args(argv)
    cv2.setNumThreads(1)  # as the service runs it
    bundle = load_bundle(Path(args.bundle))
    pairs = find_pairs(Path(args.images) if args.images else EXAMPLES, limit=args.pairs)
    decode = args.decode or bundle.manifest.preprocess.decode
    resize = args.resize or bundle.manifest.preprocess.resize
    visual = stages([v for v, _ in pairs], replace(bundle.visual_spec, decode=decode, resize=resize), args.repeats)
    tactile = stages([t for _, t in pairs], replace(bundle.tactile_spec, decode=decode, resize=resize), args.repeats)
    per_pair = sum(s[k] for s in (visual, tactile) for k in ("decode_ms", "resize_ms", "normalise_ms"))
    report = {"pairs": len(pairs), "visual": visual, "tactile": tactile, "per_pair_ms": round(per_pair, 3)}
    sys.stdout.write(json.dumps(report) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
