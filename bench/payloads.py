"""Request payloads from real encoded image files: a Touch-and-Go style folder, or examples/."""

from __future__ import annotations

from pathlib import Path

from service.client import Pair, predict_body

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _layout_pairs(folder: Path) -> list[tuple[Path, Path]]:
    """Touch-and-Go: `<session>/{video_frame,gelsight_frame}/<frame>`; examples/: `<pair>/{visual,tactile}.*`."""
    found = []
    for visual in sorted(folder.glob("*/video_frame/*")):
        tactile = visual.parent.parent / "gelsight_frame" / visual.name
        if tactile.exists():
            found.append((visual, tactile))
    for visual in sorted(folder.glob("*/visual.*")):
        found += [(visual, t) for t in sorted(visual.parent.glob("tactile.*"))[:1]]
    return found


def find_pairs(folder: Path, limit: int = 64) -> list[tuple[bytes, bytes]]:
    """(visual, tactile) file bytes of the pairs under `folder`, at most `limit`."""
    pairs = [(v.read_bytes(), t.read_bytes()) for v, t in _layout_pairs(folder)[:limit]]
    if not pairs:
        raise SystemExit(
            f"no image pairs under {folder} (want */video_frame/X with */gelsight_frame/X, or "
            f"*/visual.jpg with */tactile.png as in examples/); make some with: "
            f"python -m model_export synth --out {folder} --n 64"
        )
    return pairs


def predict_bodies(pairs: list[tuple[bytes, bytes]], pairs_per_request: int, prepared: bool = False) -> list[bytes]:
    """Pre-encoded JSON bodies for POST /predict, cycling through the files; `prepared`: the files
    are prepared frames (python -m bench.frames --prepared), sent as such (docs/api.md)."""
    bodies = []
    for start in range(len(pairs)):
        chunk = [Pair(*pairs[(start + k) % len(pairs)]) for k in range(pairs_per_request)]
        bodies.append(predict_body(chunk, matches=5, prepared=prepared))
    return bodies
