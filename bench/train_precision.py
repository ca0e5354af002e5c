"""Training's bf16 autocast against fp32 on the CPU at hand: steps/s and the loss after the same steps.

    python -m bench.train_precision --data data/train --preset supervised --steps 20 --rounds 2

Each round trains fp32 and bf16 from the same seed for the same steps, in the order A B B A
(then B A A B), each in a process of its own, so that a drifting host weighs on both alike; the
table gives each run's steps/s (the loop's own time, setup excluded) and its last step's loss, then
the median ratio. models/SCALING.md quotes it with the CPU named.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any


def cpu_name() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown"


def cpu_flags() -> set[str]:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("flags"):
            return set(line.split(":", 1)[1].split())
    return set()


def train_once(args: argparse.Namespace, bf16: bool, out: Path) -> dict[str, Any]:
    flag = ["--bf16", "true" if bf16 else "false"]
    argv = [sys.executable, "-m", "model_export", "train", "--data", str(args.data), "--out", str(out)]
    argv += ["--preset", args.preset, "--steps", str(args.steps), "--batch-size", str(args.batch_size)]
    argv += ["--img-size", str(args.img_size)] if args.img_size else []
    argv += ["--warmup-steps", "2", "--threads", str(args.threads), "--save-every", str(args.steps)]
    argv += [*flag, "--no-progress"]
    subprocess.run(argv, check=True, capture_output=True, text=True)
    meta = json.loads((out / "final.json").read_text())
    return {
        "precision": "bf16" if bf16 else "fp32",
        "steps_per_s": round(meta["step"] / meta["elapsed_s"], 4),
        "loss": meta["loss"],
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.train_precision", description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, required=True, help="a training set (`model_export synth`)")
    p.add_argument("--preset", default="supervised")
    p.add_argument("--img-size", type=int, help="override the preset's image size")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rounds", type=int, default=2, help="A B B A rounds (alternating which comes first)")
    p.add_argument("--json", type=Path, help="write the runs here too")
    args = p.parse_args(argv)
    runs = []
    with tempfile.TemporaryDirectory() as work:
        for r in range(args.rounds):
            order = [False, True, True, False] if r % 2 == 0 else [True, False, False, True]
            for i, bf16 in enumerate(order):
                runs.append(train_once(args, bf16, Path(work) / f"r{r}_{i}"))
                print(json.dumps(runs[-1]), flush=True)
    rate = {p: statistics.median(r["steps_per_s"] for r in runs if r["precision"] == p) for p in ("fp32", "bf16")}
    loss = {p: statistics.median(r["loss"] for r in runs if r["precision"] == p) for p in ("fp32", "bf16")}
    flags = sorted(cpu_flags() & {"avx512_bf16", "amx_bf16", "avx512f", "avx2"})
    size = f", {args.img_size}px" if args.img_size else ""
    print(f"\nCPU: {cpu_name()} (flags: {', '.join(flags)}), preset {args.preset}{size}, batch {args.batch_size}")
    print("| precision | steps/s (median) | loss after the same steps (median) |\n|---|---|---|")
    for precision in ("fp32", "bf16"):
        print(f"| {precision} | {rate[precision]:.3f} | {loss[precision]:.4f} |")
    print(f"\nbf16 / fp32 steps/s: {rate['bf16'] / rate['fp32']:.2f}")
    if args.json:
        args.json.write_text(json.dumps({"cpu": cpu_name(), "flags": flags, "runs": runs}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
