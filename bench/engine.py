"""Raw engine comparison on the same weights and threads, interleaved in one run.

Rows: ONNX Runtime fp32 (the bundle's model.onnx), ONNX Runtime fused fp32 (transformer optimizer),
ONNX Runtime int8 (optimizer + dynamic int8, what VITAPES_VARIANT=int8 serves), and, with
--checkpoint (the training checkpoint the bundle was exported from), PyTorch eager fp32 and PyTorch
bf16 autocast. For each engine and batch size: pairs/s and p50 latency (median of interleaved
repeats), achieved GFLOP/s against the model's FLOPs per pair, and on real image pairs the top-1
agreement per head and the minimum embedding cosine against ONNX Runtime fp32.

    python -m bench.engine --bundle models/vitapes-tag-synth --out out/bench [--checkpoint runs/default/final]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from bench.payloads import find_pairs
from service.bundle import Bundle, load_bundle
from service.preprocess import preprocess_image
from service.variants import derive_fused, derive_int8

Runner = Callable[[np.ndarray, np.ndarray], dict[str, np.ndarray]]


def ort_runner(path: Path, bundle: Bundle, threads: int) -> Runner:
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    session = ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
    m = bundle.manifest
    names = [m.outputs.embedding.onnx_name, *(h.onnx_name for h in m.outputs.heads)]

    def run(v: np.ndarray, t: np.ndarray) -> dict[str, np.ndarray]:
        return dict(zip(names, session.run(names, {"visual": v, "tactile": t}), strict=True))

    return run


def torch_runners(checkpoint: Path, bundle: Bundle, threads: int) -> dict[str, Runner]:
    import torch

    from model_export.train import load_checkpoint

    torch.set_num_threads(threads)
    model, _ = load_checkpoint(checkpoint)
    names = {"embedding": bundle.manifest.outputs.embedding.onnx_name,
             **{h.name: h.onnx_name for h in bundle.manifest.outputs.heads}}

    def make(bf16: bool) -> Runner:
        def run(v: np.ndarray, t: np.ndarray) -> dict[str, np.ndarray]:
            with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                out = model(torch.from_numpy(v), torch.from_numpy(t))
            return {names[k]: x.float().numpy() for k, x in out.items()}
        return run

    return {"pytorch eager fp32": make(False), "pytorch bf16 autocast": make(True)}


def real_inputs(bundle: Bundle, images: Path, n: int) -> tuple[np.ndarray, np.ndarray]:
    pairs = find_pairs(images, limit=n)
    v = np.stack([preprocess_image(a, bundle.visual_spec) for a, _ in pairs])
    t = np.stack([preprocess_image(b, bundle.tactile_spec) for _, b in pairs])
    return v, t


def time_interleaved(runners: dict[str, Runner], v: np.ndarray, t: np.ndarray, batches: list[int],
                     repeats: int) -> dict[tuple[str, int], list[float]]:
    """Seconds per call; the order rotates each round so drift hits every engine alike."""
    times: dict[tuple[str, int], list[float]] = {(e, b): [] for e in runners for b in batches}
    keys = list(times)
    for name, b in keys:  # warm-up: allocations and kernel selection
        runners[name](v[:b], t[:b])
    for r in range(repeats):
        for name, b in keys[r % len(keys):] + keys[:r % len(keys)]:
            start = time.perf_counter()
            runners[name](v[:b], t[:b])
            times[(name, b)].append(time.perf_counter() - start)
        sys.stderr.write(f"\rround {r + 1}/{repeats}")
    sys.stderr.write("\n")
    return times


def agreement(reference: dict[str, np.ndarray], other: dict[str, np.ndarray], emb: str) -> dict[str, float]:
    a, b = reference[emb], other[emb]
    cos = np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    out = {"min_embedding_cosine": round(float(cos.min()), 6)}
    for name in reference:
        if name != emb:
            out[f"{name}_top1_agreement"] = round(float((reference[name].argmax(1) == other[name].argmax(1)).mean()), 4)
    return out


def run_all(runners: dict[str, Runner], bundle: Bundle, v: np.ndarray, t: np.ndarray,
            batches: list[int], repeats: int) -> list[dict[str, Any]]:
    from model_export.config import ViTaPEsConfig

    arch = bundle.manifest.architecture
    flops = ViTaPEsConfig(img_size=arch.img_size, patch_size=arch.patch_size, embed_dim=arch.embed_dim,
                          depth=arch.depth, num_heads=arch.num_heads, stem_hidden=arch.stem_hidden).flops_per_pair()
    times = time_interleaved(runners, v, t, batches, repeats)
    emb = bundle.manifest.outputs.embedding.onnx_name
    reference = {k: np.concatenate([runners["onnxruntime fp32"](v[i:i + 8], t[i:i + 8])[k]
                                    for i in range(0, len(v), 8)]) for k in runners["onnxruntime fp32"](v[:1], t[:1])}
    rows = []
    for name, runner in runners.items():
        outs = [runner(v[i:i + 8], t[i:i + 8]) for i in range(0, len(v), 8)]
        agree = agreement(reference, {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}, emb)
        for b in batches:
            median = float(np.median(times[(name, b)]))
            rows.append({"engine": name, "batch": b, "pairs_per_s": round(b / median, 2),
                         "p50_ms": round(median * 1000, 2), "gflop_per_s": round(flops * b / median / 1e9, 1),
                         **agree})
    return rows


def markdown(rows: list[dict[str, Any]]) -> str:
    lines = ["| engine | batch | pairs/s | p50 ms | GFLOP/s | category top-1 agreement | min embedding cosine |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['engine']} | {r['batch']} | {r['pairs_per_s']} | {r['p50_ms']} | {r['gflop_per_s']} | "
                     f"{r.get('category_logits_top1_agreement', '-')} | {r['min_embedding_cosine']} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.engine", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bundle", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--checkpoint", help="training checkpoint of the same weights, for the PyTorch rows")
    p.add_argument("--images", default="data/eval_gelsight", help="Touch-and-Go style folder of real pairs")
    p.add_argument("--batches", default="1,8", help="batch sizes; include the service's max batch")
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--pairs", type=int, default=32, help="real pairs for the agreement figures")
    args = p.parse_args(argv)
    bundle = load_bundle(args.bundle)
    batches = sorted({int(b) for b in args.batches.split(",")})
    v, t = real_inputs(bundle, Path(args.images), max(args.pairs, max(batches)))
    with tempfile.TemporaryDirectory() as tmp:
        fused, int8 = Path(tmp) / "fused.onnx", Path(tmp) / "int8.onnx"
        arch = bundle.manifest.architecture
        derive_fused(bundle.model_path, fused, arch.num_heads, arch.embed_dim)
        derive_int8(bundle.model_path, int8, arch.num_heads, arch.embed_dim)
        runners: dict[str, Runner] = {"onnxruntime fp32": ort_runner(bundle.model_path, bundle, args.threads),
                                      "onnxruntime fused fp32": ort_runner(fused, bundle, args.threads),
                                      "onnxruntime int8": ort_runner(int8, bundle, args.threads)}
        if args.checkpoint:
            runners.update(torch_runners(Path(args.checkpoint), bundle, args.threads))
        rows = run_all(runners, bundle, v, t, batches, args.repeats)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    report = {"bundle": args.bundle, "threads": args.threads, "repeats": args.repeats, "rows": rows,
              "onnxruntime": ort.__version__}
    (out / "engine.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "engine.md").write_text(markdown(rows))
    sys.stdout.write(markdown(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
