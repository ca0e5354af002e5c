"""int8 variants of a bundle's model.onnx against ONNX Runtime fp32, in interleaved rounds.

Which int8 form pays on a CPU without VNNI or AMX: ONNX Runtime's dynamic quantisation of the
MatMuls (s8 or u8 weights, per tensor or per channel, reduce_range, constant-B MatMuls only) and
the bundle's own int8 model (NNCF's static QDQ), each timed at batch 1 and 8 on 2 threads, with the
minimum embedding cosine against fp32 on random inputs (a speed check, not the accuracy gate:
`python -m model_export quantize` measures that on real pairs).

    python -m bench.int8_variants --bundle models/vitapes-tag-synth --out out/int8 [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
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
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    paths = {"fp32": args.bundle / "model.onnx"}
    if (args.bundle / "model.int8.onnx").exists():
        paths["bundle int8 (NNCF QDQ)"] = args.bundle / "model.int8.onnx"
    arch = json.loads((args.bundle / "manifest.json").read_text())["architecture"]
    heads, width = arch["num_heads"], arch["embed_dim"]
    paths["fused fp32"] = fuse(paths["fp32"], args.out / "fused_fp32.onnx", heads, width)
    for name, options in VARIANTS.items():
        paths[name] = make_variant(
            paths["fp32"], args.out / f"{name.replace(' ', '_').replace(',', '')}.onnx", options, heads, width
        )
    sessions = {name: session(path, args.threads) for name, path in paths.items()}
    rng = np.random.default_rng(0)
    feeds = {
        b: {
            "visual": rng.standard_normal((b, 3, 224, 224), dtype=np.float32),
            "tactile": 0.3 * rng.standard_normal((b, 3, 224, 224), dtype=np.float32),
        }
        for b in BATCHES
    }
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
    print("| variant | b1 pairs/s | b8 pairs/s | b1 vs fp32 | b8 vs fp32 | min cosine (b8, random inputs) | MB |")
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
