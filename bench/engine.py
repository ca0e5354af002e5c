"""Raw engine comparison on the same weights and threads, interleaved in one run.

Rows, through the service's own engines (service.engines): ONNX Runtime fp32 and int8 (the file it
serves: its own dynamic one where the bundle has it), OpenVINO fp32, bf16 and int8 (static shapes
per batch size, as served), and with --checkpoint (the training checkpoint the bundle was exported
from) PyTorch eager fp32 and bf16 autocast; --torch-random times the same PyTorch architecture with
random weights when no checkpoint is at hand (speed only: no agreement figures). --explore adds the
variants tried for PERF notes: OpenVINO with dynamic shapes, OpenVINO THROUGHPUT with 2 streams (two
batches in flight), ONNX Runtime with spinning threads. For each row and batch size: pairs/s and p50
latency (median of interleaved repeats), achieved GFLOP/s, and on real image pairs the top-1
agreement per head and the minimum embedding cosine against ONNX Runtime fp32.

    python -m bench.engine --bundle models/vitapes-tag-synth --out out/bench [--torch-random] [--explore]

`--bundle` may be given more than once (model sizes side by side, models/SCALING.md): every
bundle's rows are timed in the same interleaved loop, each on its own preprocessed pairs, and named
`<bundle name> <engine>`; agreement and the `x ORT fp32` ratio are against that bundle's own ONNX
Runtime fp32 row. `--runtimes onnxruntime` times ONNX Runtime's rows alone: fewer engines loaded and
interleaved, for a comparison of what an AVX2 CPU serves.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from bench.payloads import find_pairs
from service.engines import registry
from service.engines.base import Engine
from service.engines.onnxruntime_engine import OnnxRuntimeEngine
from vitapes_bundle.bundle import Bundle, load_bundle
from vitapes_bundle.preprocess import preprocess_image

Runner = Callable[[np.ndarray, np.ndarray], dict[str, np.ndarray]]
CPU = ["CPUExecutionProvider"]
RUNTIMES = frozenset({"onnxruntime", "openvino"})


def engine_runner(engine: Engine) -> Runner:
    def run(v: np.ndarray, t: np.ndarray) -> dict[str, np.ndarray]:
        return engine.infer({"visual": v, "tactile": t})

    return run


def concurrent_runner(engine: Engine, calls: int) -> Runner:
    """`calls` batches at once from as many threads (what engine workers/streams do); the timing of one
    call is that of all of them, so its pairs/s is `calls` times the batch over the time."""
    pool = ThreadPoolExecutor(max_workers=calls)

    def run(v: np.ndarray, t: np.ndarray) -> dict[str, np.ndarray]:
        jobs = [pool.submit(engine.infer, {"visual": v, "tactile": t}) for _ in range(calls)]
        return [j.result() for j in jobs][0]

    return run


def service_runners(
    bundle: Bundle, threads: int, max_batch: int, explore: bool, runtimes: frozenset[str] = RUNTIMES
) -> dict[str, Runner]:
    """The service's engines of `runtimes`; ONNX Runtime fp32 always, as every ratio's reference."""
    has_int8 = "int8" in bundle.manifest.precisions
    runners = {"onnxruntime fp32": engine_runner(OnnxRuntimeEngine(bundle, bundle.model_path, "fp32", CPU, threads))}
    if has_int8 and "onnxruntime" in runtimes:
        ort_int8 = bundle.file_for("int8", "onnxruntime")
        runners["onnxruntime int8"] = engine_runner(OnnxRuntimeEngine(bundle, ort_int8, "int8", CPU, threads))
    if explore and "onnxruntime" in runtimes:
        spinning = OnnxRuntimeEngine(bundle, bundle.model_path, "fp32", CPU, threads)
        _allow_spinning(spinning, bundle, threads)
        runners["onnxruntime fp32, spinning threads"] = engine_runner(spinning)
    if "openvino" in runtimes and registry.get("openvino").installed():
        from service.engines.openvino_engine import OpenVinoEngine

        for precision in ("fp32", "bf16", "int8"):
            path = bundle.file_for("int8", "openvino") if precision == "int8" else bundle.model_path
            if precision != "int8" or has_int8:
                runners[f"openvino {precision}"] = engine_runner(
                    OpenVinoEngine(bundle, path, precision, threads, max_batch)
                )
        if explore and has_int8:
            ov_int8 = bundle.file_for("int8", "openvino")
            runners["openvino int8, dynamic shapes"] = engine_runner(
                OpenVinoEngine(bundle, ov_int8, "int8", threads, max_batch, static_shapes=False)
            )
            runners["openvino int8, THROUGHPUT 2 streams, 2 batches in flight"] = concurrent_runner(
                OpenVinoEngine(bundle, ov_int8, "int8", threads, max_batch, streams=2), 2
            )
    return runners


def gpu_runners(bundle: Bundle) -> dict[str, Runner]:
    """onnxruntime's CUDA provider (fp32) and TensorRT (fp32, fp16): what `auto` serves on a GPU."""
    from service.engines.onnxruntime_engine import gpu_providers

    have = gpu_providers()
    if not have:
        raise SystemExit("--gpu: this onnxruntime build has no CUDA/TensorRT provider (install onnxruntime-gpu)")
    runners = {"onnxruntime fp32": engine_runner(OnnxRuntimeEngine(bundle, bundle.model_path, "fp32", CPU, 0))}
    if "CUDAExecutionProvider" in have:
        runners["onnxruntime CUDA fp32"] = engine_runner(
            OnnxRuntimeEngine(bundle, bundle.model_path, "fp32", ["CUDAExecutionProvider", *CPU])
        )
    if "TensorrtExecutionProvider" in have:
        for precision in ("fp32", "fp16"):
            runners[f"onnxruntime TensorRT {precision}"] = engine_runner(
                OnnxRuntimeEngine(bundle, bundle.model_path, precision, ["TensorrtExecutionProvider", *CPU])
            )
    return runners


def _allow_spinning(engine: OnnxRuntimeEngine, bundle: Bundle, threads: int) -> None:
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.add_session_config_entry("session.intra_op.allow_spinning", "1")
    engine.session = ort.InferenceSession(str(bundle.model_path), sess_options=opts, providers=CPU)


def torch_runners(bundle: Bundle, threads: int, checkpoint: Path | None) -> dict[str, Runner]:
    import torch

    torch.set_num_threads(threads)
    if checkpoint is not None:
        from model_export.training.checkpoints import load_checkpoint

        model, _ = load_checkpoint(checkpoint)
        tag = ""
    else:
        model, tag = _random_model(bundle), ", random weights"
    model.eval()
    names = {
        "embedding": bundle.manifest.outputs.embedding.onnx_name,
        **{h.name: h.onnx_name for h in bundle.manifest.outputs.heads},
    }

    def make(bf16: bool) -> Runner:
        def run(v: np.ndarray, t: np.ndarray) -> dict[str, np.ndarray]:
            with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                out = model(torch.from_numpy(v), torch.from_numpy(t))
            return {names[k]: x.float().numpy() for k, x in out.items()}

        return run

    return {f"pytorch eager fp32{tag}": make(False), f"pytorch bf16 autocast{tag}": make(True)}


def _random_model(bundle: Bundle) -> Any:
    from model_export.config import ViTaPEsConfig
    from model_export.model import ViTaPEs

    a = bundle.manifest.architecture
    heads = tuple((h.name, len(h.labels)) for h in bundle.manifest.outputs.heads)
    return ViTaPEs(
        ViTaPEsConfig(
            img_size=a.img_size,
            patch_size=a.patch_size,
            embed_dim=a.embed_dim,
            depth=a.depth,
            num_heads=a.num_heads,
            stem_hidden=a.stem_hidden,
            heads=heads,
        )
    )


def real_inputs(bundle: Bundle, images: Path, n: int) -> tuple[np.ndarray, np.ndarray]:
    """`n` preprocessed pairs from the folder, its pairs repeated in turn where it holds fewer (the
    examples/ folder holds 6): a batch of 8 must be 8 pairs, or its pairs/s reads a third high."""
    pairs = find_pairs(images, limit=n)
    if not pairs:
        raise SystemExit(f"{images}: no image pairs found")
    pairs = [pairs[i % len(pairs)] for i in range(n)]
    v = np.stack([preprocess_image(a, bundle.visual_spec) for a, _ in pairs])
    t = np.stack([preprocess_image(b, bundle.tactile_spec) for _, b in pairs])
    return v, t


def time_interleaved(
    runners: dict[str, Runner], v: np.ndarray, t: np.ndarray, batches: list[int], repeats: int
) -> dict[tuple[str, int], list[float]]:
    """Seconds per call; the order rotates each round so drift hits every engine alike."""
    times: dict[tuple[str, int], list[float]] = {(e, b): [] for e in runners for b in batches}
    keys = list(times)
    for name, b in keys:  # warm-up: allocations and kernel selection
        runners[name](v[:b], t[:b])
    for r in range(repeats):
        for name, b in keys[r % len(keys) :] + keys[: r % len(keys)]:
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


def _all_outputs(runner: Runner, v: np.ndarray, t: np.ndarray) -> dict[str, np.ndarray]:
    outs = [runner(v[i : i + 8], t[i : i + 8]) for i in range(0, len(v), 8)]
    return {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}


def flops_per_pair(bundle: Bundle) -> float:
    from model_export.config import ViTaPEsConfig

    a = bundle.manifest.architecture
    return ViTaPEsConfig(
        img_size=a.img_size,
        patch_size=a.patch_size,
        embed_dim=a.embed_dim,
        depth=a.depth,
        num_heads=a.num_heads,
        stem_hidden=a.stem_hidden,
        tactile_keep=a.tactile_keep,
        attentive_keep=a.attentive_keep,
        attentive_from=a.attentive_from,
        merge_tokens=a.merge_tokens,
    ).flops_per_pair()


def with_inputs(runner: Runner, v: np.ndarray, t: np.ndarray) -> Runner:
    """`runner` fed its own bundle's pairs, sliced to the batch asked for: bundles timed in one loop
    may preprocess the same images differently."""

    def run(batch_v: np.ndarray, batch_t: np.ndarray) -> dict[str, np.ndarray]:
        return runner(v[: len(batch_v)], t[: len(batch_t)])

    return run


def rows_for(
    runners: dict[str, Runner],
    bundle: Bundle,
    v: np.ndarray,
    t: np.ndarray,
    batches: list[int],
    times: dict[tuple[str, int], list[float]],
    per_call: dict[str, int],
    prefix: str = "",
) -> list[dict[str, Any]]:
    """One row per engine and batch size of one bundle, from the interleaved `times` (keyed by the
    prefixed engine name)."""
    flops = flops_per_pair(bundle)
    emb = bundle.manifest.outputs.embedding.onnx_name
    reference = _all_outputs(runners["onnxruntime fp32"], v, t)
    rows: list[dict[str, Any]] = []
    for name, runner in runners.items():
        agree = {} if "random weights" in name else agreement(reference, _all_outputs(runner, v, t), emb)
        for b in batches:
            median = float(np.median(times[(prefix + name, b)]))
            pairs = b * per_call.get(name, 1)
            rows.append(
                {
                    "engine": prefix + name,
                    "batch": b,
                    "pairs_per_s": round(pairs / median, 2),
                    "p50_ms": round(median * 1000, 2),
                    "gflop_per_s": round(flops * pairs / median / 1e9, 1),
                    **agree,
                }
            )
    base = {int(r["batch"]): float(r["pairs_per_s"]) for r in rows if r["engine"] == prefix + "onnxruntime fp32"}
    for r in rows:
        r["vs_onnxruntime_fp32"] = round(float(r["pairs_per_s"]) / base[int(r["batch"])], 2)
    return rows


def markdown(rows: list[dict[str, Any]]) -> str:
    lines = [
        "| engine | batch | pairs/s | x ORT fp32 | p50 ms | GFLOP/s | category top-1 agreement "
        "| min embedding cosine |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['engine']} | {r['batch']} | {r['pairs_per_s']} | {r['vs_onnxruntime_fp32']} | "
            f"{r['p50_ms']} | {r['gflop_per_s']} | {r.get('category_logits_top1_agreement', '-')} | "
            f"{r.get('min_embedding_cosine', '-')} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m bench.engine", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--bundle", required=True, action="append", help="a bundle; give it again to time several")
    p.add_argument("--out", required=True)
    p.add_argument("--checkpoint", help="training checkpoint of the same weights, for the PyTorch rows")
    p.add_argument("--torch-random", action="store_true", help="PyTorch rows with random weights (speed only)")
    p.add_argument("--explore", action="store_true", help="also the variants tried for the PERF notes")
    p.add_argument("--gpu", action="store_true", help="GPU rows (CUDA, TensorRT fp32/fp16) instead of the CPU ones")
    p.add_argument("--images", default="data/eval_gelsight", help="Touch-and-Go style folder of real pairs")
    p.add_argument("--batches", default="1,8", help="batch sizes; include the service's max batch")
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--pairs", type=int, default=32, help="real pairs for the agreement figures")
    p.add_argument(
        "--runtimes",
        default="onnxruntime,openvino",
        help="the runtimes whose rows are timed (ONNX Runtime fp32 always is): fewer engines, a shorter run",
    )
    args = p.parse_args(argv)
    if len(args.bundle) > 1 and (args.checkpoint or args.torch_random or args.gpu):
        p.error("--checkpoint, --torch-random and --gpu time one bundle: give --bundle once")
    batches = sorted({int(b) for b in args.batches.split(",")})
    args.runtimes = frozenset(r.strip() for r in args.runtimes.split(","))
    if not args.runtimes <= RUNTIMES:
        p.error(f"--runtimes: each of {sorted(RUNTIMES)}, got {sorted(args.runtimes - RUNTIMES)}")
    timed = [_bundle_runners(path, args, batches, prefixed=len(args.bundle) > 1) for path in args.bundle]
    names = [bundle.manifest.name for bundle, *_ in timed]
    if len(set(names)) < len(names):
        p.error(f"--bundle: each bundle must have its own name to be told apart in one run, got {names}")
    everything = {
        prefix + name: with_inputs(r, v, t) for bundle, runners, v, t, prefix in timed for name, r in runners.items()
    }
    per_call = {name: 2 for name in everything if "2 batches in flight" in name}
    first_v, first_t = timed[0][2], timed[0][3]
    times = time_interleaved(everything, first_v, first_t, batches, args.repeats)
    rows = [
        row
        for bundle, runners, v, t, prefix in timed
        for row in rows_for(runners, bundle, v, t, batches, times, _unprefixed(per_call, prefix), prefix)
    ]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    report = {
        "bundles": args.bundle,
        "threads": args.threads,
        "repeats": args.repeats,
        "runtimes": sorted(args.runtimes),
        "rows": rows,
        "gflop_per_pair": {b.manifest.name: round(flops_per_pair(b) / 1e9, 2) for b, *_ in timed},
    }
    (out / "engine.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "engine.md").write_text(markdown(rows))
    sys.stdout.write(markdown(rows))
    return 0


def _bundle_runners(
    path: str, args: argparse.Namespace, batches: list[int], prefixed: bool
) -> tuple[Bundle, dict[str, Runner], np.ndarray, np.ndarray, str]:
    bundle = load_bundle(path)
    v, t = real_inputs(bundle, Path(args.images), max(args.pairs, max(batches)))
    runners = (
        gpu_runners(bundle)
        if args.gpu
        else service_runners(bundle, args.threads, max(batches), args.explore, args.runtimes)
    )
    if args.checkpoint or args.torch_random:
        runners.update(torch_runners(bundle, args.threads, Path(args.checkpoint) if args.checkpoint else None))
    prefix = f"{bundle.manifest.name} " if prefixed else ""
    return bundle, runners, v, t, prefix


def _unprefixed(per_call: dict[str, int], prefix: str) -> dict[str, int]:
    return {name[len(prefix) :]: n for name, n in per_call.items() if name.startswith(prefix)}


if __name__ == "__main__":
    sys.exit(main())
