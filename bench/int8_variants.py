"""int8 variants of a bundle's model.onnx against ONNX Runtime fp32, in interleaved rounds.

Which int8 form pays on a CPU without VNNI or AMX: ONNX Runtime's dynamic quantisation of the
MatMuls (s8 or u8 weights, per tensor or per channel, reduce_range, constant-B MatMuls only, after
ONNX Runtime's transformer fusions or not), the bundle's own int8 model (NNCF's static QDQ) and,
with --calib-data, static forms calibrated here (ONNX Runtime's QDQ u8s8/s8s8, reduce_range; NNCF
with and without SmoothQuant, the attention MatMuls quantised or in float), each timed at batch 1
and 8 on 2 threads, with the minimum embedding cosine against fp32 on random inputs, or with
--calib-data on 8 of its test pairs (a speed check, not the accuracy gate: `python -m model_export
quantize` measures that on real pairs).

    python -m bench.int8_variants --bundle models/vitapes-tag-synth --out out/int8 [--rounds 3] \
        [--calib-data data/eval_gelsight]
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort

VARIANTS: dict[str, dict[str, Any]] = {
    "dynamic s8": {"per_channel": False, "reduce_range": False, "weight": "s8"},
    "dynamic s8 per-channel": {"per_channel": True, "reduce_range": False, "weight": "s8"},
    "dynamic s8 reduce_range": {"per_channel": False, "reduce_range": True, "weight": "s8"},
    "dynamic u8": {"per_channel": False, "reduce_range": False, "weight": "u8"},
    "dynamic s8 const-B only": {"per_channel": False, "reduce_range": False, "weight": "s8", "const_b": True},
    "dynamic s8 const-B only per-channel": {
        "per_channel": True,
        "reduce_range": False,
        "weight": "s8",
        "const_b": True,
    },
    "fused, dynamic s8": {"per_channel": False, "reduce_range": False, "weight": "s8", "fused": True},
    "fused, dynamic s8 per-channel": {"per_channel": True, "reduce_range": False, "weight": "s8", "fused": True},
}
# Static (calibrated) forms, made with --calib-data: ONNX Runtime's quantize_static to QDQ (MatMuls
# only, the patch embeddings and stem in float as the shipped NNCF file has them) and NNCF with
# its SmoothQuant on or off and the attention's MatMuls quantised or kept in float.
STATIC_VARIANTS: dict[str, dict[str, Any]] = {
    "static QDQ u8s8 per-channel": {"tool": "ort", "activation": "u8", "reduce_range": False},
    "static QDQ u8s8 per-channel reduce_range": {"tool": "ort", "activation": "u8", "reduce_range": True},
    "static QDQ s8s8 per-channel": {"tool": "ort", "activation": "s8", "reduce_range": False},
    "NNCF (shipped recipe)": {"tool": "nncf", "smooth_quant": True, "attention": True},
    "NNCF without SmoothQuant": {"tool": "nncf", "smooth_quant": False, "attention": True},
    "NNCF, attention MatMuls in float": {"tool": "nncf", "smooth_quant": True, "attention": False},
}
ATTENTION_MATMULS = r".*/attn/MatMul(_1)?$"  # q @ k and attn @ v (model_export/model.py)
BATCHES = {1: 5, 8: 2}  # batch size -> calls per round


def fuse(source: Path, out: Path, heads: int, width: int) -> Path:
    """ONNX Runtime's transformer fusions (Attention, SkipLayerNormalization, BiasGelu) on the fp32
    graph; the dynamic quantiser then turns Attention into QAttention (int8 QKV projection)."""
    from onnxruntime.transformers.optimizer import optimize_model

    if not out.exists():
        fused = optimize_model(str(source), model_type="vit", num_heads=heads, hidden_size=width, opt_level=0)
        print(f"fused {source.name}: {fused.get_fused_operator_statistics()}")
        fused.save_model_to_file(str(out))
    return out


def make_variant(source: Path, out: Path, options: dict[str, Any], heads: int, width: int) -> Path:
    from onnxruntime.quantization import QuantType, quantize_dynamic

    if not out.exists():
        if options.get("fused"):
            source = fuse(source, out.with_name("fused_fp32.onnx"), heads, width)
        quantize_dynamic(
            str(source),
            str(out),
            op_types_to_quantize=["MatMul", "Attention"],
            per_channel=options["per_channel"],
            reduce_range=options["reduce_range"],
            weight_type=QuantType.QInt8 if options["weight"] == "s8" else QuantType.QUInt8,
            extra_options={
                "MatMulConstBOnly": bool(options.get("const_b")),
                "DefaultTensorType": onnx.TensorProto.FLOAT,
            },
        )
    return out


def calibration(bundle_dir: Path, data: Path, pairs: int) -> list[dict[str, np.ndarray]]:
    """Single preprocessed pairs of the data's train split, as the quantize verb calibrates."""
    from model_export.quantize import feeds_of
    from vitapes_bundle.bundle import load_bundle

    batches, _ = feeds_of(load_bundle(bundle_dir), data, "train", pairs, batch=1)
    return batches


def make_static(source: Path, out: Path, options: dict[str, Any], calib: list[dict[str, np.ndarray]]) -> Path:
    """model_export.quantize's own static quantisers, with this variant's options."""
    from model_export.quantize import quantize_nncf, quantize_ort_static

    if out.exists():
        return out
    if options["tool"] == "ort":
        quantize_ort_static(source, out, calib, activation=options["activation"], reduce_range=options["reduce_range"])
    else:
        also_float = () if options["attention"] else (ATTENTION_MATMULS,)
        quantize_nncf(source, out, calib, smooth_quant=options["smooth_quant"], also_float=also_float)
    return out


def random_feeds() -> dict[int, dict[str, np.ndarray]]:
    rng = np.random.default_rng(0)
    return {
        b: {
            "visual": rng.standard_normal((b, 3, 224, 224), dtype=np.float32),
            "tactile": 0.3 * rng.standard_normal((b, 3, 224, 224), dtype=np.float32),
        }
        for b in BATCHES
    }


def real_feeds(bundle_dir: Path, data: Path) -> dict[int, dict[str, np.ndarray]]:
    """Test-split pairs, preprocessed as served: a calibrated model fed random inputs would be fed
    ranges it was never calibrated for, and its cosine would say nothing."""
    from model_export.quantize import feeds_of
    from vitapes_bundle.bundle import load_bundle

    batches, _ = feeds_of(load_bundle(bundle_dir), data, "test", max(BATCHES), batch=max(BATCHES))
    return {b: {k: v[:b] for k, v in batches[0].items()} for b in BATCHES}


def session(path: Path, threads: int) -> ort.InferenceSession:
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")  # as the service runs it
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def min_cosine(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.min((a * b).sum(1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bundle", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument(
        "--calib-data",
        type=Path,
        help="Touch-and-Go style folder: also the static forms, calibrated on its train split",
    )
    p.add_argument("--calib-pairs", type=int, default=64)
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    from model_export.half_weights import expand_half, has_half_weights

    paths = {"fp32": args.bundle / "model.onnx"}
    proto = onnx.load(str(paths["fp32"]))
    if has_half_weights(proto):  # the quantisers look for float32 weight initializers
        paths["fp32"] = args.out / "float32.onnx"
        onnx.save(expand_half(proto), str(paths["fp32"]))
    if (args.bundle / "model.int8.onnx").exists():
        paths["bundle int8 (NNCF QDQ)"] = args.bundle / "model.int8.onnx"
    arch = json.loads((args.bundle / "manifest.json").read_text())["architecture"]
    heads, width = arch["num_heads"], arch["embed_dim"]
    paths["fused fp32"] = fuse(paths["fp32"], args.out / "fused_fp32.onnx", heads, width)
    for name, options in VARIANTS.items():
        paths[name] = make_variant(
            paths["fp32"], args.out / f"{name.replace(' ', '_').replace(',', '')}.onnx", options, heads, width
        )
    if args.calib_data:
        calib = calibration(args.bundle, args.calib_data, args.calib_pairs)
        for name, options in STATIC_VARIANTS.items():
            target = args.out / f"{re.sub(r'[^a-z0-9]+', '_', name.lower())}.onnx"
            paths[name] = make_static(paths["fp32"], target, options, calib)
    sessions = {name: session(path, args.threads) for name, path in paths.items()}
    feeds = real_feeds(args.bundle, args.calib_data) if args.calib_data else random_feeds()
    reference = sessions["fp32"].run(None, feeds[8])[0]
    cosine = {name: min_cosine(s.run(None, feeds[8])[0], reference) for name, s in sessions.items()}
    times: dict[tuple[str, int], list[float]] = {(n, b): [] for n in sessions for b in BATCHES}
    for _ in range(args.rounds):  # interleaved: every variant in every round
        for name, s in sessions.items():
            for b, calls in BATCHES.items():
                for _ in range(calls):
                    start = time.perf_counter()
                    s.run(None, feeds[b])
                    times[(name, b)].append(time.perf_counter() - start)
    base = {b: statistics.median(times[("fp32", b)]) for b in BATCHES}
    inputs = "test pairs" if args.calib_data else "random inputs"
    print(f"| variant | b1 pairs/s | b8 pairs/s | b1 vs fp32 | b8 vs fp32 | min cosine (b8, {inputs}) | MB |")
    print("|---|---|---|---|---|---|---|")
    for name in sessions:
        m1, m8 = statistics.median(times[(name, 1)]), statistics.median(times[(name, 8)])
        size = paths[name].stat().st_size / 1e6
        print(
            f"| {name} | {1 / m1:.2f} | {8 / m8:.2f} | {base[1] / m1:.2f}x | {base[8] / m8:.2f}x | "
            f"{cosine[name]:.5f} | {size:.1f} |"
        )


if __name__ == "__main__":
    main()
