"""Whether a bundle may decode its frames faster than training did: measured, then declared.

`python -m model_export decode-check --bundle B --data D [--decode X] [--resize Y] [--apply]`
preprocesses the test split of D twice through the service's own code (vitapes_bundle.preprocess): as the
model was trained (every pixel decoded, "full", then cv2.INTER_AREA) and as it would be served
(default "jpeg-dct-scaled": libjpeg's 1/2, 1/4 or 1/8 decode that still covers the model's input;
`--resize cv2.INTER_LINEAR`: a bilinear resize). Both run through ONNX Runtime fp32 and are
compared on the precisions' gate (vitapes_bundle.bundle.GATE: top-1 agreement, minimum embedding cosine,
accuracy). With --apply, and only if the gate passes, manifest.json gets `preprocess.decode`,
`preprocess.resize` and the check.
"""

from __future__ import annotations

import json
import logging
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from model_export.data.samples import data_sensor, tactile_spec_of
from model_export.data.tag import TagItem, labels_of, read_split
from model_export.quantize import compare, engines_to_check, int8_files, run_engine, spread
from service.engines.onnxruntime_engine import OnnxRuntimeEngine
from vitapes_bundle.bundle import MANIFEST, Bundle, DecodeCheck, PrecisionCheck, load_bundle, write_manifest
from vitapes_bundle.preprocess import InputSpec, preprocess_image
from vitapes_bundle.sensors import load_frame

logger = logging.getLogger(__name__)

SCALED = "jpeg-dct-scaled"
AREA, LINEAR = "cv2.INTER_AREA", "cv2.INTER_LINEAR"
TRAINED = ("full", AREA)  # how training decodes: the check's reference


def tactile_spec_as(bundle: Bundle, sensor: str | None, decode: str, resize: str) -> InputSpec:
    """`bundle`'s tactile spec for `sensor`, decoding as given; a no-contact frame is re-read the same
    way, as the service reads it under that manifest (vitapes_bundle.bundle.load_sensor_frames)."""
    spec = replace(tactile_spec_of(bundle, sensor), decode=decode, resize=resize)
    reference = bundle.manifest.preprocess.tactile_reference
    if spec.reference is None or reference is None:
        return spec
    frame = bundle.path / reference.frames[sensor or reference.trained_on]
    return spec.with_reference(load_frame(frame, spec.with_reference(None)))


def feeds(
    bundle: Bundle, root: Path, items: list[TagItem], decode: str, resize: str, batch: int = 8
) -> list[dict[str, np.ndarray]]:
    """The pairs preprocessed as the service would with `decode` and `resize`, as ONNX input batches."""
    visual = replace(bundle.visual_spec, decode=decode, resize=resize)
    tactile = tactile_spec_as(bundle, data_sensor(root), decode, resize)

    def one(item: TagItem) -> tuple[np.ndarray, np.ndarray]:
        return (
            preprocess_image(item.visual_path(root).read_bytes(), visual),
            preprocess_image(item.tactile_path(root).read_bytes(), tactile),
        )

    with ThreadPoolExecutor(max_workers=2) as pool:  # cv2 releases the GIL while decoding
        pairs = list(pool.map(one, items))
    names = bundle.manifest.inputs
    return [
        {
            names.visual.onnx_name: np.stack([v for v, _ in pairs[i : i + batch]]),
            names.tactile.onnx_name: np.stack([t for _, t in pairs[i : i + batch]]),
        }
        for i in range(0, len(pairs), batch)
    ]


def check_decode(
    bundle: Bundle,
    data: Path,
    limit: int = 500,
    threads: int = 2,
    others: bool = True,
    decode: str = SCALED,
    resize: str = AREA,
) -> tuple[DecodeCheck, dict[str, PrecisionCheck]]:
    """The gate for serving `decode` and `resize` on ONNX Runtime fp32; and, for the report only,
    every other precision the bundle has, fed frames so decoded, against ONNX Runtime fp32 fed them
    as in training (what the service serves after the change, against what the model card's figures
    were measured on)."""
    if bundle.manifest.architecture.tactile_channels != 3:
        raise ValueError("decode-check handles one-sensor bundles (Touch-and-Go style data) only")
    items = spread(read_split(data, "test"), limit)
    if not items:
        raise ValueError(f"{data}: the test split has no pairs")
    labels, where = labels_of(items), f"{data} test split"
    scaled_feeds = feeds(bundle, data, items, decode, resize)
    engines = engines_to_check(bundle, int8_files(bundle), threads) if others else {}
    fp32 = engines.pop(("onnxruntime", "fp32"), None) or OnnxRuntimeEngine(
        bundle, bundle.model_path, "fp32", ["CPUExecutionProvider"], threads
    )
    full = run_engine(fp32, feeds(bundle, data, items, *TRAINED))
    found = compare(bundle, full, run_engine(fp32, scaled_feeds), labels, "onnxruntime", where)
    check = DecodeCheck(
        pairs=found.pairs,
        data=found.data,
        decode=decode,
        resize=resize,
        top1_agreement=found.top1_agreement,
        min_cosine=found.min_cosine,
        accuracy=found.accuracy,
        full_decode_accuracy=found.fp32_accuracy,
    )
    measured = {
        f"{runtime} {precision}": compare(bundle, full, run_engine(engine, scaled_feeds), labels, runtime, where)
        for (runtime, precision), engine in engines.items()
    }
    return check, measured


def decode_check(
    bundle_dir: Path,
    data: Path,
    limit: int = 500,
    apply: bool = False,
    decode: str = SCALED,
    resize: str = AREA,
    others: bool = True,
) -> dict[str, Any]:
    """Measure the check; with `apply` and a pass, declare `decode` and `resize` in the manifest.
    `others`: also report every other engine fed frames so decoded."""
    bundle = load_bundle(bundle_dir)
    sizes = {name: spec.size for name, spec in (("visual", bundle.visual_spec), ("tactile", bundle.tactile_spec))}
    check, measured = check_decode(bundle, data, limit, others=others, decode=decode, resize=resize)
    failures = check.failures()
    on_others = {
        k: {**c.model_dump(exclude={"runtime", "data", "pairs"}), "gate": c.failures() or "passes"}
        for k, c in measured.items()
    }
    report: dict[str, Any] = {
        "bundle": str(bundle_dir),
        "input_sizes": sizes,
        "check": check.model_dump(),
        "failures": failures,
        "applied": False,
        "served_decoding_on_other_engines_against_trained_fp32": on_others,
    }
    if apply and not failures:
        manifest = json.loads((bundle_dir / MANIFEST).read_text())
        manifest["preprocess"].update(decode=decode, resize=resize, decode_check=check.model_dump())
        write_manifest(bundle_dir, manifest)
        load_bundle(bundle_dir)  # the final gate: the manifest's own validator re-judges the check
        report["applied"] = True
    logger.info("decode check: %s", "; ".join(failures) or "passes the gate")
    return report
