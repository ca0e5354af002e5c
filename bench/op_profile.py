"""Where an engine's time goes: ONNX Runtime's own profiler over one model file at one batch size.

Each operator type's share of the kernel time, its milliseconds per call and, for the operators
that multiply matrices (MatMul and its fused and quantised forms, Conv), the multiply-adds they do
and the rate they reach (GOP/s, two operations per multiply-add): set against the CPU's peak, this
says how far a faster kernel could take the model and which part of it stays in the way. Random
inputs (timing only; real pairs ran within 3% of random ones, docs/performance.md). The first
`--warmup` calls are left out of the figures.

    python -m bench.op_profile --model models/vitapes-tag-synth/model.int8.ort-dynamic.onnx --batch 8 \
        --out out/op_profile [--calls 5] [--threads 2] [--top 12]
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

# The operators whose work is a matrix product with input 0 as the left operand, [..., M, K].
MATMUL_OPS = {"MatMul", "FusedMatMul", "MatMulInteger", "MatMulIntegerToFloat", "DynamicQuantizeMatMul", "Gemm"}


def kernel_events(trace: list[dict[str, Any]], skip_runs: int) -> list[dict[str, Any]]:
    """The per-node kernel events of the runs after the first `skip_runs` (ORT names them
    `<node>_kernel_time`; a run's events sit between its `model_run` markers)."""
    runs = sorted(e["ts"] for e in trace if e.get("cat") == "Session" and e.get("name") == "model_run")
    start = runs[skip_runs] - 1 if len(runs) > skip_runs else math.inf
    kernels = [e for e in trace if e.get("cat") == "Node" and e.get("name", "").endswith("_kernel_time")]
    return [e for e in kernels if e["ts"] + e["dur"] >= start]


def _shapes(args: dict[str, Any], key: str) -> list[list[int]]:
    return [next(iter(s.values())) for s in args.get(key, [])]


def multiply_adds(op: str, args: dict[str, Any]) -> int:
    """Multiply-adds of one call of a matrix-product node, from the shapes ORT recorded (0: not one)."""
    inputs, outputs = _shapes(args, "input_type_shape"), _shapes(args, "output_type_shape")
    if not inputs or not outputs:
        return 0
    if op in MATMUL_OPS:
        # K is input 0's last axis: ORT's trace does not record a FusedMatMul's transA, which the
        # graphs here (attention's scaled Q x K^T) do not set.
        return int(np.prod(outputs[0], dtype=np.int64)) * int(inputs[0][-1])
    if op == "Conv" and len(inputs) > 1 and len(inputs[1]) >= 3:
        return int(np.prod(outputs[0], dtype=np.int64)) * int(np.prod(inputs[1][1:], dtype=np.int64))
    return 0


def summarise(events: list[dict[str, Any]], calls: int, top: int) -> dict[str, Any]:
    """Per operator type: share of kernel time, ms per call, GOP/s; and the `top` slowest nodes."""
    by_op: dict[str, dict[str, float]] = defaultdict(lambda: {"us": 0.0, "macs": 0.0})
    by_node: dict[str, list[Any]] = {}
    for e in events:
        op, name = e["args"].get("op_name", "?"), e["name"].removesuffix("_kernel_time")
        by_op[op]["us"] += e["dur"]
        by_op[op]["macs"] += multiply_adds(op, e["args"])
        by_node.setdefault(name, [op, 0.0])[1] += e["dur"]
    total = sum(v["us"] for v in by_op.values()) or 1.0
    ops = [
        {
            "op": op,
            "share": round(v["us"] / total, 4),
            "ms_per_call": round(v["us"] / calls / 1000, 3),
            "gop_per_s": round(2 * v["macs"] / v["us"] / 1000, 1) if v["macs"] else None,
        }
        for op, v in sorted(by_op.items(), key=lambda kv: -kv[1]["us"])
    ]
    nodes = [
        {"node": name, "op": op, "share": round(us / total, 4)}
        for name, (op, us) in sorted(by_node.items(), key=lambda kv: -kv[1][1])[:top]
    ]
    return {"kernel_ms_per_call": round(total / calls / 1000, 2), "ops": ops, "nodes": nodes}


def profile(model: Path, batch: int, calls: int, warmup: int, threads: int) -> dict[str, Any]:
    """Run the model `warmup + calls` times under ORT's profiler; the summary of the last `calls`."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")  # as the service runs it
    options.enable_profiling = True
    with tempfile.TemporaryDirectory() as tmp:
        options.profile_file_prefix = str(Path(tmp) / "ort")
        session = ort.InferenceSession(str(model), options, providers=["CPUExecutionProvider"])
        rng = np.random.default_rng(0)
        feeds = {
            i.name: rng.random([batch, *(d if isinstance(d, int) else 1 for d in i.shape[1:])], dtype=np.float32)
            for i in session.get_inputs()
        }
        for _ in range(warmup + calls):
            session.run(None, feeds)
        trace = json.loads(Path(session.end_profiling()).read_text())
    return {
        "model": str(model),
        "batch": batch,
        "threads": threads,
        "calls": calls,
        **summarise(kernel_events(trace, warmup), calls, top=12),
    }


def markdown(result: dict[str, Any], top_ops: int) -> str:
    lines = [
        f"`{result['model']}`, batch {result['batch']}, {result['threads']} threads: "
        f"{result['kernel_ms_per_call']} ms of kernels a call ({result['calls']} calls)",
        "",
        "| operator | share of kernel time | ms a call | GOP/s |",
        "|---|---|---|---|",
    ]
    for o in result["ops"][:top_ops]:
        rate = "" if o["gop_per_s"] is None else o["gop_per_s"]
        lines.append(f"| {o['op']} | {100 * o['share']:.1f}% | {o['ms_per_call']} | {rate} |")
    lines += ["", "| node | operator | share |", "|---|---|---|"]
    lines += [f"| `{n['node']}` | {n['op']} | {100 * n['share']:.1f}% |" for n in result["nodes"]]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m bench.op_profile", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--model", type=Path, required=True, help="an ONNX file, e.g. a bundle's model.onnx")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--calls", type=int, default=5)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--top", type=int, default=12, help="operator types in the table")
    args = p.parse_args(argv)
    if not args.model.is_file():
        p.error(f"--model {args.model}: no such file")
    if args.batch < 1 or args.calls < 1 or args.warmup < 0:
        p.error("--batch and --calls must be at least 1, --warmup at least 0")
    result = profile(args.model, args.batch, args.calls, args.warmup, args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    stem = f"{args.model.stem}.b{args.batch}"
    (args.out / f"{stem}.json").write_text(json.dumps(result, indent=2))
    (args.out / f"{stem}.md").write_text(markdown(result, args.top))
    print(markdown(result, args.top), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
