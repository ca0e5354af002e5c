"""Request payloads from real encoded image files (a Touch-and-Go style folder)."""

from __future__ import annotations

import base64
import json
from pathlib import Path


def find_pairs(folder: Path, limit: int = 64) -> list[tuple[bytes, bytes]]:
    """(visual, tactile) file bytes from `<folder>/<session>/{video_frame,gelsight_frame}/<frame>.jpg`."""
    pairs = []
    for visual in sorted(folder.glob("*/video_frame/*")):
        tactile = visual.parent.parent / "gelsight_frame" / visual.name
        if tactile.exists():
            pairs.append((visual.read_bytes(), tactile.read_bytes()))
        if len(pairs) == limit:
            break
    if not pairs:
        raise SystemExit(f"no image pairs under {folder} (want */video_frame/X and */gelsight_frame/X); make some "
                         f"with: python -m model_export synth --out {folder} --n 64")
    return pairs


def predict_bodies(pairs: list[tuple[bytes, bytes]], pairs_per_request: int) -> list[bytes]:
    """Pre-encoded JSON bodies for POST /predict, cycling through the files."""
    bodies = []
    for start in range(len(pairs)):
        chunk = [pairs[(start + k) % len(pairs)] for k in range(pairs_per_request)]
        body = {"pairs": [{"visual": base64.b64encode(v).decode(), "tactile": base64.b64encode(t).decode()}
                          for v, t in chunk], "matches": 5}
        bodies.append(json.dumps(body).encode())
    return bodies
