"""The model card `ship` writes: its measured sections rendered from the run's own results.

Every figure in it comes from a report of this run (the checkpoint's metadata, export's parity,
the precisions' checks, evaluate's report), so the card cannot drift from the bundle. What a
measurement cannot say (what the data is, who the model is for) is the user's to add below.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from model_export.ship import ShipConfig


def render_card(
    cfg: ShipConfig,
    meta: dict[str, Any],
    export: dict[str, Any],
    precisions: dict[str, Any],
    decoding: dict[str, Any],
    report: dict[str, Any],
    command: str | None,
) -> str:
    name = cfg.name or cfg.out.name
    sections = [
        f"# {name} {cfg.version}\n",
        "Written by `python -m model_export ship` from this run's own results; every figure below is measured.\n",
        *([f"Made with:\n\n```\n{command}\n```\n"] if command else []),
        training_section(meta),
        evaluation_section(report),
        precisions_section(precisions, export),
        decoding_section(decoding),
    ]
    return "\n".join(sections)


def training_section(meta: dict[str, Any]) -> str:
    arch, prov = meta["config"], meta.get("provenance", {})
    options = meta.get("options", {})
    commit = prov.get("commit") or "unknown"
    dirty = " (with uncommitted changes)" if prov.get("dirty") else ""
    versions = ", ".join(f"{k} {v}" for k, v in prov.get("versions", {}).items() if v)
    return (
        "## Training\n\n"
        f"- Architecture: preset `{arch['preset']}`, D={arch['embed_dim']}, L={arch['depth']}, h={arch['num_heads']}, "
        f"{arch['img_size']}x{arch['img_size']} inputs, heads {', '.join(h for h, _ in arch['heads'])}.\n"
        f"- Data: `{meta['data']}`; {meta['step']} steps of batch {options.get('batch_size')}, "
        f"lr {options.get('lr')}, in {float(meta.get('elapsed_s', 0)):.0f} s ({options.get('device', 'cpu')}).\n"
        f"- Code: commit `{commit}`{dirty}; {versions}.\n"
        "- The resolved config, the data's split files' sha256 and the versions are the manifest's `provenance`.\n"
    )


def evaluation_section(report: dict[str, Any]) -> str:
    rows = [(k, v) for k, v in report["manifest_metrics"].items()]
    table = "\n".join(f"| {k} | {100 * v:.1f} |" for k, v in rows)
    return (
        "## Evaluation\n\n"
        f"`python -m model_export evaluate` on `{report['data']}` ({report['test_pairs']} test pairs"
        + (f"; transfer: `{report['cross_sensor_data']}`" if "cross_sensor_data" in report else "")
        + "), top-1 in %:\n\n| metric | % |\n|---|---|\n"
        + table
        + "\n"
    )


def precisions_section(precisions: dict[str, Any], export: dict[str, Any]) -> str:
    lines = [
        "## Precisions\n",
        "Export's parity against torch, max abs difference per output: "
        + ", ".join(f"{k} {v:.1e}" for k, v in export["parity_max_abs"].items())
        + ".\n",
    ]
    checks = precisions.get("checks", {})
    if checks:
        lines.append("| runtime and precision | category agreement | min cosine | gate |\n|---|---|---|---|")
        for key, c in checks.items():
            agreement = next(iter(c.get("top1_agreement", {}).values()), float("nan"))
            gate = "passes" if not c.get("failures") else "; ".join(c["failures"])
            lines.append(f"| {key} | {100 * agreement:.1f} | {c.get('min_cosine', float('nan')):.5f} | {gate} |")
        lines.append("")
    served = ", ".join(["fp32 (model.onnx)", *(p for p in precisions.get("kept", []) if p != "fp32")])
    lines.append(f"Served: {served}.")
    for precision, failures in precisions.get("left_out", {}).items():
        lines.append(f"Left out, failing the gate everywhere: {precision} ({'; '.join(failures)}).")
    return "\n".join(lines) + "\n"


def decoding_section(decoding: dict[str, Any]) -> str:
    if not decoding.get("checked"):
        return "## Decoding\n\nThe training's own: every pixel decoded, then cv2.INTER_AREA to the input size.\n"
    check = decoding["check"]
    return (
        "## Decoding\n\n"
        f"Served with `{decoding['decode']}`, which passed its check against the training's decoding on "
        f"{check.get('pairs')} pairs (min cosine {check.get('min_cosine', float('nan')):.5f}).\n"
    )
