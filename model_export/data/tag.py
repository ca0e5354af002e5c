"""Touch-and-Go loader: `<root>/<YYYYMMDD_HHMMSS>/{video_frame,gelsight_frame}/<10-digit>.jpg`.

Split files `train.txt` / `test.txt` hold `folder/frame.jpg,material_id`; `*_rough.txt` the same paths
with 0 (smooth) / 1 (rough); hardness follows from the material id; names come from
`category_reference.txt` (`Name: id`). The synthetic generator writes this same layout.
"""

from __future__ import annotations

import hashlib
import logging
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model_export.data.pairs import PairSet
from model_export.heads import TAG_HEADS, TagRow
from vitapes_bundle.preprocess import ImageLimits, decode_image, resize_rgb

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class TagItem:
    rel_path: str  # "20220601_182052/0000033833.jpg"
    labels: dict[str, int]  # head -> label (heads.TAG_HEADS' tag_label)

    @property
    def category(self) -> int:
        return self.labels["category"]

    @property
    def instance(self) -> str:
        """The recording folder: one object, several touches."""
        return self.rel_path.split("/", 1)[0]

    def visual_path(self, root: Path) -> Path:
        folder, frame = self.rel_path.split("/", 1)
        return root / folder / "video_frame" / frame

    def tactile_path(self, root: Path) -> Path:
        folder, frame = self.rel_path.split("/", 1)
        return root / folder / "gelsight_frame" / frame


def _read_labels(path: Path) -> dict[str, int]:
    labels: dict[str, int] = {}
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        rel, sep, label = line.strip().rpartition(",")
        if not sep or not label.strip().lstrip("-").isdigit():
            raise ValueError(f"{path}:{lineno}: expected 'folder/frame.jpg,label', got {line!r}")
        labels[rel] = int(label)
    return labels


def read_category_names(root: Path) -> list[str]:
    """`category_reference.txt` -> names ordered by id."""
    pairs = []
    for line in (root / "category_reference.txt").read_text().splitlines():
        if line.strip():
            name, _, idx = line.rpartition(":")
            pairs.append((int(idx), name.strip()))
    return [name for _, name in sorted(pairs)]


def read_split(root: Path, split: str) -> list[TagItem]:
    """Items of `<split>.txt` with rough labels from `<split>_rough.txt` (missing -> error), labelled
    for every head of the material model as its declaration says (heads.Head.tag_label)."""
    split_file = root / f"{split}.txt"
    if not split_file.exists():
        raise FileNotFoundError(f"{split_file} not found: is {root} a Touch-and-Go style folder?")
    categories = _read_labels(split_file)
    rough = _read_labels(root / f"{split}_rough.txt")
    missing = [rel for rel in categories if rel not in rough]
    if missing:
        raise ValueError(f"{root / f'{split}_rough.txt'} lacks {len(missing)} paths, e.g. {missing[0]}")
    return [
        TagItem(rel, {h.name: h.tag_label(TagRow(cat, rough[rel])) for h in TAG_HEADS if h.tag_label})
        for rel, cat in categories.items()
    ]


def load_image(path: Path, size: tuple[int, int]) -> np.ndarray:
    """File -> (H, W, 3) uint8 RGB at the model's size, via the service's own decode and resize."""
    limits = ImageLimits(max_bytes=64 * 1024 * 1024, max_pixels=100_000_000)
    return resize_rgb(decode_image(path.read_bytes(), limits), size)


def load_pairs(
    root: Path, items: list[TagItem], size: tuple[int, int], cache: bool = True, progress: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """All pairs as uint8 arrays (N, H, W, 3) visual and tactile; cached beside the data as .npy."""
    from tqdm import tqdm

    digest = hashlib.sha1("\n".join(i.rel_path for i in items).encode()).hexdigest()[:12]
    cache_file = root / f".cache_{digest}_{size[0]}x{size[1]}.npz"
    if cache and cache_file.exists():
        with np.load(cache_file) as data:
            return data["visual"], data["tactile"]
    visual = np.empty((len(items), *size, 3), np.uint8)
    tactile = np.empty_like(visual)

    def one(i: int) -> None:
        visual[i] = load_image(items[i].visual_path(root), size)
        tactile[i] = load_image(items[i].tactile_path(root), size)

    with ThreadPoolExecutor(max_workers=2) as pool:  # cv2 releases the GIL while decoding
        list(
            tqdm(
                pool.map(one, range(len(items))),
                total=len(items),
                desc=f"load {root.name}",
                unit="pair",
                disable=not progress,
            )
        )
    if cache:
        np.savez(cache_file, visual=visual, tactile=tactile)
    return visual, tactile


def labels_of(items: list[TagItem]) -> dict[str, np.ndarray]:
    return {h.name: np.array([i.labels[h.name] for i in items], np.int64) for h in TAG_HEADS}


def load(root: Path, split: str, size: tuple[int, int]) -> PairSet:
    """The split as the `PairSet` the trainer and the evaluator use (the heads of heads.TAG_HEADS)."""
    items = read_split(root, split)
    visual, tactile = load_pairs(root, items, size, progress=False)
    names = {h.name: list(h.labels) if h.labels else read_category_names(root) for h in TAG_HEADS}
    return PairSet([i.rel_path for i in items], [i.instance for i in items], visual, tactile, labels_of(items), names)
