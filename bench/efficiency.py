"""Accuracy against speed for bundles and their pruned variants: one table and one plot.

Speed comes from one interleaved `bench.engine` run (its engine.json: every variant timed in the
same loop); accuracy from `python -m model_export evaluate --json` files, or, for a bundle named
without one, from its manifest's `training.metrics` (written by the same command at export).

    python -m bench.efficiency --engine out/bench_eff/engine.json \\
        --variant "default 1.2.0=vitapes-tag-synth@1.2.0" \\
        --variant "K49=mod_k49_a0_f1:out/eval_mod_k49_a0_f1.json" --out out/efficiency

`--variant LABEL=ENGINE_NAME[:EVAL_JSON[,FRESH_JSON...]]`: ENGINE_NAME is the bundle's manifest
name as engine.json names its rows (the part before " onnxruntime"); a name may carry `@VERSION` to
read the metrics of a bundle folder's manifest, given by `--bundle NAME@VERSION=FOLDER` (then leave
EVAL_JSON empty: `NAME@VERSION:,FRESH_JSON`), or `#int8` (or `#fp32`) to take that precision's rows
alone (a variant that is one model file: its accuracy is that file's). FRESH_JSON: evaluate --json
files of other sets, a second table. Writes OUT.md and OUT.png (or --plot PATH).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from model_export.heads import TAG_HEADS, top1_columns

# The material model's heads (model_export/heads.py), then the transfer figure.
HEADS = (*top1_columns(), "cross_sensor_category_top1")
HEAD_NAMES = [head.name for head in TAG_HEADS]


def engine_rows(engine: dict[str, Any], name: str, only: str = "") -> dict[tuple[str, int], float]:
    """(precision, batch) -> pairs/s of ONNX Runtime's rows for the bundle `name` (`only`: of that
    precision alone)."""
    rows = {}
    for row in engine["rows"]:
        bundle, _, rest = row["engine"].partition(" onnxruntime ")
        if bundle == name and rest in ((only,) if only else ("fp32", "int8")):
            rows[(rest, int(row["batch"]))] = float(row["pairs_per_s"])
    if not rows:
        raise SystemExit(
            f"engine.json has no ONNX Runtime rows for {name!r}: names are {sorted(engine['gflop_per_pair'])}"
        )
    return rows


def accuracy(source: str, bundles: dict[str, Path]) -> dict[str, float]:
    """The head figures (fractions) of an evaluate --json file, or of a bundle's manifest."""
    if source in bundles:
        data = json.loads((bundles[source] / "manifest.json").read_text())["training"]["metrics"]
    else:
        data = json.loads(Path(source).read_text())
    return {k: float(data[k]) for k in HEADS}


def variant_row(spec: str, engine: dict[str, Any], bundles: dict[str, Path]) -> dict[str, Any]:
    label, sep, rest = spec.partition("=")
    if not sep:
        raise SystemExit(f"--variant {spec!r}: write LABEL=ENGINE_NAME[:EVAL_JSON]")
    name, _, files = rest.partition(":")
    eval_json, *fresh = files.split(",")
    name, _, only = name.partition("#")
    if only not in ("", "fp32", "int8"):
        raise SystemExit(f"--variant {spec!r}: #{only}: write #fp32 or #int8")
    engine_name = name.partition("@")[0]
    return {
        "label": label,
        "gflop": engine["gflop_per_pair"][engine_name],
        "speed": engine_rows(engine, engine_name, only),
        "accuracy": accuracy(eval_json or name, bundles),
        "fresh": [(json.loads(Path(f).read_text())["data"], accuracy(f, bundles)) for f in fresh],
    }


def fresh_table(rows: list[dict[str, Any]]) -> str:
    """Each variant's figures on the other sets: each head's top-1 and GelSight Mini's category."""
    sets = list(dict.fromkeys(data for r in rows for data, _ in r["fresh"]))  # in the order given
    head = "| variant | " + " | ".join(f"{d}: {' / '.join(HEAD_NAMES)}, GelSight Mini" for d in sets)
    lines = [head + " |", "|---" * (len(sets) + 1) + "|"]
    for r in rows:
        found = dict(r["fresh"])
        cells = [
            " / ".join(f"{100 * found[d][k]:.1f}" for k in HEADS[:-1]) + f", {100 * found[d][HEADS[-1]]:.1f}"
            if d in found
            else "-"
            for d in sets
        ]
        lines.append(f"| {r['label']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def table(rows: list[dict[str, Any]]) -> str:
    columns = ["GFLOP a pair", "ORT fp32 b1 / b8 pairs/s", "ORT int8 b1 / b8 pairs/s", *HEAD_NAMES]
    columns.append("category, GelSight Mini")
    head = "| variant | " + " | ".join(columns) + " |\n" + "|---" * (len(columns) + 1) + "|\n"

    def speeds(row: dict[str, Any], precision: str) -> str:
        s = row["speed"]
        return " / ".join(f"{s[(precision, b)]:.2f}" if (precision, b) in s else "-" for b in (1, 8))

    lines = [
        f"| {r['label']} | {r['gflop']:.2f} | {speeds(r, 'fp32')} | {speeds(r, 'int8')} | "
        + " | ".join(f"{100 * r['accuracy'][k]:.1f}" for k in HEADS)
        + " |"
        for r in rows
    ]
    return head + "\n".join(lines) + "\n"


def category(row: dict[str, Any]) -> float:
    """Category top-1 % averaged over the evaluation set and the fresh sets given."""
    figures: list[dict[str, float]] = [row["accuracy"], *(acc for _, acc in row["fresh"])]
    return 100 * sum(f["category_top1"] for f in figures) / len(figures)


def place_labels(ax: Any, points: list[tuple[float, float, str]]) -> None:
    """Annotate each point at the first of a few offsets where its label overlaps no label placed
    before (greedy), so that the labels of close points stay legible."""
    ax.figure.canvas.draw()  # fixes the axes' limits: data map to pixels from here on
    placed: list[tuple[float, float, float, float]] = []  # label boxes, in points
    for x, y, label in sorted(points):
        px, py = (v * 72.0 / ax.figure.dpi for v in ax.transData.transform((x, y)))
        width, height = 3.9 * len(label), 8.0  # a 7-point label, roughly
        offsets = [(4.0, dy) for dy in (-3.0, 6.0, -12.0, 15.0, -21.0, 24.0)] + [(-4.0 - width, -3.0)]
        for dx, dy in offsets:
            box = (px + dx, py + dy, px + dx + width, py + dy + height)
            if not any(box[0] < b[2] and b[0] < box[2] and box[1] < b[3] and b[1] < box[3] for b in placed):
                break
        placed.append(box)
        ax.annotate(label, (x, y), textcoords="offset points", xytext=(dx, dy), fontsize=7)


def plot(rows: list[dict[str, Any]], out: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 6))
    labelled: list[tuple[float, float, str]] = []
    for precision, marker in (("fp32", "o"), ("int8", "s")):
        points = [(r["speed"].get((precision, 8), 0.0), category(r), r["label"]) for r in rows]
        points = [p for p in points if p[0]]
        ax.scatter([p[0] for p in points], [p[1] for p in points], marker=marker, label=f"ONNX Runtime {precision}")
        labelled += points
    place_labels(ax, labelled)
    ax.set_xlabel("pairs/s at batch 8 (one interleaved bench.engine run)")
    sets = "the evaluation set and the fresh sets" if any(r["fresh"] for r in rows) else "the evaluation set"
    ax.set_ylabel(f"category top-1 %, mean of {sets}", fontsize=8)
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--engine", required=True, help="bench.engine's engine.json")
    parser.add_argument("--variant", action="append", required=True, help="LABEL=ENGINE_NAME[:EVAL_JSON]")
    parser.add_argument("--bundle", action="append", default=[], help="NAME@VERSION=FOLDER: metrics from its manifest")
    parser.add_argument("--title", default="accuracy against speed")
    parser.add_argument("--out", required=True, help="writes OUT.md and OUT.png")
    parser.add_argument("--plot", help="the plot's path instead of OUT.png")
    args = parser.parse_args()
    engine = json.loads(Path(args.engine).read_text())
    bundles = {k: Path(v) for k, _, v in (b.partition("=") for b in args.bundle)}
    rows = [variant_row(spec, engine, bundles) for spec in args.variant]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    text = table(rows) + ("\n" + fresh_table(rows) if any(r["fresh"] for r in rows) else "")
    out.with_suffix(".md").write_text(text)
    plot(rows, Path(args.plot) if args.plot else out.with_suffix(".png"), args.title)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
