"""int8 models made where the data is, and the accuracy gate measured for every runtime/precision.

`quantize_bundle` (the `quantize` verb; `export --calib-data` calls it too):
1. calibration: real training-distribution pairs (the data's train split), preprocessed exactly as
   the service does (vitapes_bundle.preprocess);
2. post-training static quantisation of model.onnx to a QDQ ONNX file that both runtimes read:
   NNCF (default; transformer-aware: it keeps the softmax/LayerNorm/GELU inputs in float) or ONNX
   Runtime's quantize_static (MatMuls only, u8 activations x s8 weights, the form MLAS runs on AMX);
3. the gate: every runtime/precision this machine has (ONNX Runtime int8, OpenVINO fp32/bf16/int8)
   runs the evaluation pairs (the test split) through the service's own engines and is compared with
   ONNX Runtime fp32: top-1 agreement per head, minimum embedding cosine, accuracy per head;
4. the int8 file goes into the bundle with its sha256, the checks into manifest.json `precisions`,
   and the bundle is loaded again as the final gate. Nothing at serving time needs torch or data.
"""

from __future__ import annotations

import json
import logging
import os
import re
import time
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import onnx

from model_export.data.samples import data_sensor, tactile_spec_of
from model_export.data.tag import TagItem, labels_of, load_pairs, read_split
from model_export.half_weights import expand_half, float32_path
from service.engines.base import Engine
from service.engines.probe import cpu_model
from vitapes_bundle.bundle import MANIFEST, Bundle, PrecisionCheck, load_bundle, write_manifest
from vitapes_bundle.preprocess import normalise_batch

logger = logging.getLogger(__name__)

INT8_FILE = "model.int8.onnx"
ORT_DYNAMIC_FILE = "model.int8.ort-dynamic.onnx"
METHODS = ("nncf", "ort-static", "ort-dynamic")
ORT_DYNAMIC_METHOD = (
    "onnxruntime dynamic quantisation: weight MatMuls s8 per tensor, activations quantised per call; "
    "attention MatMuls, patch embeddings and stem in float"
)
# Kept in float: the patch-embedding Convs (their input is the normalised image, whose calibrated
# range clips the brightest and darkest pixels of unseen pairs) and the token-wise stem g (after the
# LeakyReLU). Quantised, they broke the minimum embedding cosine on the evaluation pairs; in float
# it holds, for a small share of the model's FLOPs (models/vitapes-tag-synth/MODEL_CARD.md, Precisions).
FLOAT_PATTERN = r".*(/patch_[a-z]+/|/stem/).*"


def spread(items: list[TagItem], limit: int) -> list[TagItem]:
    """Up to `limit` items taken round-robin over categories, so a calibration subset sees every class."""
    by_class: dict[int, list[TagItem]] = defaultdict(list)
    for item in items:
        by_class[item.category].append(item)
    queues = [by_class[c] for c in sorted(by_class)]
    out: list[TagItem] = []
    for rank in range(max(map(len, queues), default=0)):
        out += [q[rank] for q in queues if rank < len(q)]
    return out[:limit]


def feeds_of(
    bundle: Bundle, data: Path, split: str, limit: int, batch: int = 8
) -> tuple[list[dict[str, np.ndarray]], dict[str, np.ndarray]]:
    """Preprocessed batches of a split (`limit` pairs spread over the categories) as
    {graph input name: (B,C,H,W)}, and the labels per head."""
    items = spread(read_split(data, split), limit)
    if not items:
        raise ValueError(f"{data}: split {split!r} has no pairs")
    v, t = load_pairs(data, items, bundle.visual_spec.size)
    tactile = tactile_spec_of(bundle, data_sensor(data))
    names = bundle.manifest.inputs
    feeds = [
        {
            names.visual.onnx_name: normalise_batch(v[i : i + batch], bundle.visual_spec),
            names.tactile.onnx_name: normalise_batch(t[i : i + batch], tactile),
        }
        for i in range(0, len(items), batch)
    ]
    return feeds, labels_of(items)


def _single_pairs(feeds: list[dict[str, np.ndarray]]) -> Iterator[dict[str, np.ndarray]]:
    for batch in feeds:
        n = len(next(iter(batch.values())))
        for i in range(n):
            yield {k: v[i : i + 1] for k, v in batch.items()}


def quantize_nncf(
    src: Path,
    dst: Path,
    calib: list[dict[str, np.ndarray]],
    smooth_quant: bool = True,
    also_float: tuple[str, ...] = (),
) -> None:
    """The shipped recipe by default; `smooth_quant=False` and more float node patterns
    (`also_float`) are the variants bench.int8_variants times."""
    import nncf
    from nncf.quantization.advanced_parameters import AdvancedQuantizationParameters, AdvancedSmoothQuantParameters

    logging.getLogger("nncf").setLevel(logging.WARNING)  # it logs every node it leaves in float
    samples = list(_single_pairs(calib))
    model = expand_half(onnx.load(str(src)))  # NNCF quantises the MatMuls whose weight is an initializer
    no_smoothing = AdvancedQuantizationParameters(smooth_quant_alphas=AdvancedSmoothQuantParameters(matmul=-1))
    quantized = nncf.quantize(
        model,
        nncf.Dataset(samples),
        model_type=nncf.ModelType.TRANSFORMER,
        subset_size=len(samples),
        ignored_scope=nncf.IgnoredScope(patterns=[FLOAT_PATTERN, *also_float]),
        **({} if smooth_quant else {"advanced_parameters": no_smoothing}),
    )
    onnx.save(quantized, str(dst))


def quantize_ort_static(
    src: Path,
    dst: Path,
    calib: list[dict[str, np.ndarray]],
    activation: str = "u8",
    reduce_range: bool = False,
) -> None:
    """MatMuls only, per channel, s8 weights; u8 (default) or s8 activations, reduce_range or not."""
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    class Reader(CalibrationDataReader):  # type: ignore[misc]
        def __init__(self) -> None:
            self._it = _single_pairs(calib)

        def get_next(self) -> dict[str, np.ndarray] | None:
            return next(self._it, None)

    keep_float = [
        n.name for n in onnx.load(str(src), load_external_data=False).graph.node if re.fullmatch(FLOAT_PATTERN, n.name)
    ]
    with float32_path(src) as float32:
        quantize_static(
            str(float32),
            str(dst),
            Reader(),
            quant_format=QuantFormat.QDQ,
            op_types_to_quantize=["MatMul"],
            nodes_to_exclude=keep_float,
            per_channel=True,
            reduce_range=reduce_range,
            activation_type=QuantType.QUInt8 if activation == "u8" else QuantType.QInt8,
            weight_type=QuantType.QInt8,
        )


def quantize_ort_dynamic(src: Path, dst: Path) -> None:
    """Weights int8 ahead of time, activations quantised per call: no calibration data. Only the
    MatMuls with a constant (weight) operand: the attention's activation x activation MatMuls stay
    float, which kept the embeddings closest to fp32 and ran fastest on an AVX2-only CPU
    (bench/int8_variants.py; docs/performance.md). The stem's MatMuls stay float too, as in the
    static files (FLOAT_PATTERN; the patch embeddings are Convs, float here anyway): quantised, they
    alone took the Minimal 1.2.0's minimum embedding cosine below the gate (0.989; 0.99996 with
    them in float), for 3-10% of its int8 pairs/s at batch 8 on a Zen 3 (its card, Speed)."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    keep_float = [
        n.name for n in onnx.load(str(src), load_external_data=False).graph.node if re.fullmatch(FLOAT_PATTERN, n.name)
    ]
    with float32_path(src) as float32:
        quantize_dynamic(
            str(float32),
            str(dst),
            op_types_to_quantize=["MatMul"],
            per_channel=False,
            weight_type=QuantType.QInt8,
            nodes_to_exclude=keep_float,
            extra_options={"MatMulConstBOnly": True},
        )


def run_engine(engine: Engine, feeds: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """All batches through one engine -> {onnx output name: (N, ...)}."""
    names = {engine.input_names["visual"]: "visual", engine.input_names["tactile"]: "tactile"}
    outs = [engine.infer({names[k]: v for k, v in batch.items()}) for batch in feeds]
    return {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}


def compare(
    bundle: Bundle,
    reference: dict[str, np.ndarray],
    other: dict[str, np.ndarray],
    labels: dict[str, np.ndarray],
    runtime: str,
    data: str,
) -> PrecisionCheck:
    m = bundle.manifest
    a, b = reference[m.outputs.embedding.onnx_name], other[m.outputs.embedding.onnx_name]
    cos = np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)).clip(min=1e-12)
    agree, acc, ref_acc = {}, {}, {}
    for h in m.outputs.heads:
        ref_top, top = reference[h.onnx_name].argmax(1), other[h.onnx_name].argmax(1)
        agree[h.name] = round(float((ref_top == top).mean()), 4)
        if h.name in labels:
            acc[h.name] = round(float((top == labels[h.name]).mean()), 4)
            ref_acc[h.name] = round(float((ref_top == labels[h.name]).mean()), 4)
    return PrecisionCheck(
        runtime=runtime,
        cpu=cpu_model(),
        pairs=len(a),
        data=data,
        top1_agreement=agree,  # type: ignore[arg-type]
        min_cosine=round(float(cos.min()), 5),
        accuracy=acc,
        fp32_accuracy=ref_acc,
    )


def int8_files(bundle: Bundle) -> dict[str, Path]:
    """The int8 model file each runtime serves from this bundle (none without an int8 precision)."""
    if "int8" not in bundle.manifest.precisions:
        return {}
    return {runtime: bundle.file_for("int8", runtime) for runtime in ("onnxruntime", "openvino")}


def engines_to_check(bundle: Bundle, int8: dict[str, Path], threads: int) -> dict[tuple[str, str], Engine]:
    """Every runtime/precision this machine can run for the bundle (ONNX Runtime fp32 first), int8
    from each runtime's file in `int8`; one that fails to build is logged and left out (so it is
    never marked verified)."""
    from service.engines import registry
    from service.engines.onnxruntime_engine import OnnxRuntimeEngine
    from service.engines.selection import cpu_cannot_run, cpu_flags

    cpu = ["CPUExecutionProvider"]
    wanted: dict[tuple[str, str], Any] = {
        ("onnxruntime", "fp32"): lambda: OnnxRuntimeEngine(bundle, bundle.model_path, "fp32", cpu, threads)
    }
    if "onnxruntime" in int8:
        wanted[("onnxruntime", "int8")] = lambda: OnnxRuntimeEngine(bundle, int8["onnxruntime"], "int8", cpu, threads)
    if registry.get("openvino").installed():
        from service.engines.openvino_engine import OpenVinoEngine

        for precision in ("fp32", "bf16"):
            if why := cpu_cannot_run(precision, cpu_flags()):  # bf16 here would be fp32 again: nothing to verify
                logger.warning("openvino %s cannot be checked on this CPU, left unverified: %s", precision, why)
                continue
            wanted[("openvino", precision)] = lambda p=precision: OpenVinoEngine(bundle, bundle.model_path, p, threads)
        if "openvino" in int8:
            wanted[("openvino", "int8")] = lambda: OpenVinoEngine(bundle, int8["openvino"], "int8", threads)
    engines = {}
    for key, build in wanted.items():
        try:
            engines[key] = build()
        except Exception as exc:  # noqa: BLE001 - a runtime that cannot load the file is simply not verified
            logger.warning("%s %s cannot run this model, left unverified: %s", *key, str(exc).splitlines()[0])
    return engines


def check_precisions(
    bundle: Bundle, int8: dict[str, Path], eval_data: Path, limit: int, threads: int
) -> dict[tuple[str, str], PrecisionCheck]:
    feeds, labels = feeds_of(bundle, eval_data, "test", limit)
    engines = engines_to_check(bundle, int8, threads)
    reference = run_engine(engines.pop(("onnxruntime", "fp32")), feeds)
    checks = {}
    for (runtime, precision), engine in engines.items():
        start = time.perf_counter()
        checks[(runtime, precision)] = compare(
            bundle, reference, run_engine(engine, feeds), labels, runtime, f"{eval_data} test split"
        )
        logger.info(
            "%s %s: %s (%.1fs)",
            runtime,
            precision,
            checks[(runtime, precision)].failures() or "passes",
            time.perf_counter() - start,
        )
    return checks


def _runtime_mode(precision: str) -> dict[str, str]:
    """The manifest entry of a precision that is a runtime mode of model.onnx (fp32, bf16), checks aside."""
    return {"file": "model.onnx", "method": f"{precision} as a runtime mode of model.onnx"}


def record_checks(bundle_dir: Path, checks: dict[tuple[str, str], PrecisionCheck]) -> None:
    """Write measured checks into manifest.json `precisions` (check-precisions --write): each
    replaces that runtime's check of its precision, keeping the model file and method the old one
    named; fp32 and bf16, runtime modes of model.onnx, are added where the manifest has none. int8
    needs the bundle's int8 file first (`quantize`)."""
    manifest = json.loads((bundle_dir / MANIFEST).read_text())
    precisions = manifest.setdefault("precisions", {})
    for (runtime, precision), check in checks.items():
        entry = precisions.get(precision)
        if entry is None:
            if precision == "int8":
                continue
            entry = precisions[precision] = {**_runtime_mode(precision), "checks": []}
        old = next((c for c in entry["checks"] if c["runtime"] == runtime), {})
        new = check.model_copy(update={"file": old.get("file"), "method": old.get("method")})
        entry["checks"] = [c for c in entry["checks"] if c["runtime"] != runtime] + [new.model_dump()]
    write_manifest(bundle_dir, manifest)
    load_bundle(bundle_dir)


def quantize_bundle(
    bundle_dir: Path,
    data: Path,
    eval_data: Path | None = None,
    method: str = "nncf",
    calib_pairs: int = 300,
    eval_pairs: int = 500,
    threads: int = 0,
) -> dict[str, Any]:
    """Write model.int8.onnx into the bundle and its gate results into manifest.json; returns a report.
    `ort-dynamic` instead adds ONNX Runtime's own int8 file beside the others (add_ort_dynamic)."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}")
    eval_data = eval_data or data
    if method == "ort-dynamic":
        return add_ort_dynamic(bundle_dir, eval_data, eval_pairs, threads)
    bundle = load_bundle(bundle_dir)
    calib, _ = feeds_of(bundle, data, "train", calib_pairs)
    staged = bundle_dir / f".{INT8_FILE}.tmp"
    start = time.perf_counter()
    (quantize_nncf if method == "nncf" else quantize_ort_static)(bundle.model_path, staged, calib)
    seconds = time.perf_counter() - start
    n_calib = sum(len(next(iter(b.values()))) for b in calib)
    logger.info("quantised with %s from %d calibration pairs in %.1fs", method, n_calib, seconds)
    checks = check_precisions(bundle, {"onnxruntime": staged, "openvino": staged}, eval_data, eval_pairs, threads)
    os.replace(staged, bundle_dir / INT8_FILE)
    describe = f"{method} post-training static quantisation (QDQ), {n_calib} calibration pairs from {data} train split"
    manifest = json.loads((bundle_dir / MANIFEST).read_text())
    manifest["precisions"] = {
        "int8": {
            "file": INT8_FILE,
            "method": describe,
            "checks": [c.model_dump() for (_, p), c in checks.items() if p == "int8"],
        },
        **{
            p: {**_runtime_mode(p), "checks": [c.model_dump() for (_, q), c in checks.items() if q == p]}
            for p in ("fp32", "bf16")
            if any(q == p for _, q in checks)
        },
    }
    write_manifest(bundle_dir, manifest)
    load_bundle(bundle_dir)
    return {
        "method": method,
        "quantize_seconds": round(seconds, 1),
        "calibration_pairs": n_calib,
        "int8_bytes": (bundle_dir / INT8_FILE).stat().st_size,
        "checks": {
            f"{r} {p}": {
                **c.model_dump(include={"top1_agreement", "min_cosine", "accuracy", "fp32_accuracy"}),
                "failures": c.failures(),
            }
            for (r, p), c in checks.items()
        },
    }


def add_ort_dynamic(bundle_dir: Path, eval_data: Path, eval_pairs: int = 500, threads: int = 0) -> dict[str, Any]:
    """ONNX Runtime's int8 from its own dynamically quantised file, the bundle's other precisions
    kept: the file goes in beside model.int8.onnx (which OpenVINO keeps serving), and the
    onnxruntime int8 check, measured now on the evaluation pairs, names it. A bundle without int8
    gets an int8 precision of this file alone. Run it after `quantize --method nncf`, which rewrites
    every precision."""
    from service.engines.onnxruntime_engine import OnnxRuntimeEngine

    bundle = load_bundle(bundle_dir)
    staged = bundle_dir / f".{ORT_DYNAMIC_FILE}.tmp"
    start = time.perf_counter()
    quantize_ort_dynamic(bundle.model_path, staged)
    seconds = time.perf_counter() - start
    feeds, labels = feeds_of(bundle, eval_data, "test", eval_pairs)
    cpu = ["CPUExecutionProvider"]
    reference = run_engine(OnnxRuntimeEngine(bundle, bundle.model_path, "fp32", cpu, threads), feeds)
    int8 = run_engine(OnnxRuntimeEngine(bundle, staged, "int8", cpu, threads), feeds)
    check = compare(bundle, reference, int8, labels, "onnxruntime", f"{eval_data} test split")
    check = check.model_copy(update={"file": ORT_DYNAMIC_FILE, "method": ORT_DYNAMIC_METHOD})
    logger.info("onnxruntime int8 (%s): %s", ORT_DYNAMIC_FILE, check.failures() or "passes")
    os.replace(staged, bundle_dir / ORT_DYNAMIC_FILE)
    manifest = json.loads((bundle_dir / MANIFEST).read_text())
    precisions = manifest.setdefault("precisions", {})
    entry = precisions.get("int8") or {"file": ORT_DYNAMIC_FILE, "method": ORT_DYNAMIC_METHOD, "checks": []}
    entry["checks"] = [c for c in entry["checks"] if c["runtime"] != "onnxruntime"] + [check.model_dump()]
    precisions["int8"] = entry
    write_manifest(bundle_dir, manifest)
    load_bundle(bundle_dir)
    return {
        "method": "ort-dynamic",
        "quantize_seconds": round(seconds, 1),
        "int8_bytes": (bundle_dir / ORT_DYNAMIC_FILE).stat().st_size,
        "checks": {
            "onnxruntime int8": {
                **check.model_dump(
                    include={"file", "cpu", "top1_agreement", "min_cosine", "accuracy", "fp32_accuracy"}
                ),
                "failures": check.failures(),
            }
        },
    }


def precisions_report(
    bundle_dir: Path, data: Path, pairs: int, threads: int, int8_file: Path | None, write: bool
) -> dict[str, dict[str, Any]]:
    """The `check-precisions` verb: each runtime and precision measured against fp32, by name, with
    its file and the gate's failures (`write`: recorded in the manifest)."""
    bundle = load_bundle(bundle_dir)
    int8 = {"onnxruntime": int8_file} if int8_file else int8_files(bundle)
    checks = check_precisions(bundle, int8, data, pairs, threads)

    def file_of(runtime: str, precision: str) -> str:
        return str(int8_file) if int8_file and precision == "int8" else bundle.file_for(precision, runtime).name

    if write:
        record_checks(bundle_dir, checks)
    return {
        f"{runtime} {precision}": {
            **c.model_dump(include={"pairs", "cpu", "top1_agreement", "min_cosine", "accuracy", "fp32_accuracy"}),
            "file": file_of(runtime, precision),
            "failures": c.failures(),
        }
        for (runtime, precision), c in checks.items()
    }
