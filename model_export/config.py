"""ViTaPEs hyper-parameters: one frozen dataclass, named presets as tiny factories."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal

from model_export.heads import TAG_HEADS

PEKind = Literal["learned", "sinusoidal", "none"]
StemKind = Literal["nonlinear", "linear", "none", "pe_after"]
Modalities = Literal["both", "visual", "tactile"]

DEFAULT_HEADS: tuple[tuple[str, int], ...] = tuple((head.name, head.classes) for head in TAG_HEADS)


class ConfigError(ValueError):
    """A model configuration that cannot be built; the command line prints it as the reason it exits 2."""


@dataclass(frozen=True)
class ViTaPEsConfig:
    """Architecture of a ViTaPEs encoder plus its linear task heads.

    local_pe: per-modality PE added to the patch tokens (before the stem g, unless stem="pe_after").
    global_pe: PE of shape (1+N, D) added to the joint sequence after g.
    stem: g = Linear(D, stem_hidden) -> LeakyReLU -> Linear(stem_hidden, D) ("nonlinear"); a single
      Linear(D, D) ("linear"); no stem ("none"); or nonlinear g with the local PEs added after it
      ("pe_after", the paper's ablation).
    modalities: "both" is ViTaPEs; "visual" / "tactile" drop the other stream (single-modality
      ablations; the ONNX model still takes both inputs and ignores the unused one).
    """

    preset: str = "supervised"
    img_size: int = 224
    patch_size: int = 16
    visual_channels: int = 3
    tactile_channels: int = 3
    embed_dim: int = 384
    depth: int = 6
    num_heads: int = 6
    mlp_ratio: float = 4.0
    stem_hidden: int = 768
    leaky_slope: float = 0.01
    local_pe: PEKind = "learned"
    global_pe: PEKind = "learned"
    stem: StemKind = "nonlinear"
    modalities: Modalities = "both"
    # Multiplies the fixed sine-cosine tables (amplitude 1) of local_pe/global_pe "sinusoidal": the
    # stem's output starts about 0.07 RMS, so unscaled tables hold 99% of the joint sequence's energy
    # at initialisation. 0.028 gives them the learned tables' initial RMS (0.02 std).
    sinusoid_scale: float = 1.0
    dropout: float = 0.0
    # Contact-aware tactile token pruning: keep only the `tactile_keep` tactile patches whose
    # difference frame (frame minus the no-contact frame) carries the most energy; 0 keeps all.
    # K is static, so the graph's shapes stay fixed (batching, int8, OpenVINO); the chosen
    # patches keep their own local and global PEs.
    tactile_keep: int = 0
    # Pruning of inattentive tokens in later blocks (EViT): from block `attentive_from` on, after
    # that block's attention, only CLS and the `attentive_keep` tokens CLS attends to most go on
    # (0: none pruned). Static K too.
    attentive_keep: int = 0
    attentive_from: int = 1
    # EViT's fused token: the tokens attentive pruning drops are averaged into one (weighted by
    # CLS's attention), which the later blocks attend to as to the tokens it stands for.
    attentive_fuse: bool = False
    # Token merging (ToMe, Bolya et al. 2023): in every block, after its attention, the
    # `merge_tokens` tokens most similar (by their keys) to a partner are averaged into it, so
    # each block carries r fewer tokens than the one before (0: none merged). Static r too.
    merge_tokens: int = 0
    heads: tuple[tuple[str, int], ...] = field(default=DEFAULT_HEADS)

    def __post_init__(self) -> None:
        if self.img_size % self.patch_size:
            raise ConfigError(f"img_size {self.img_size} is not a multiple of patch_size {self.patch_size}")
        if self.embed_dim % self.num_heads:
            raise ConfigError(f"embed_dim {self.embed_dim} is not divisible by num_heads {self.num_heads}")
        if self.tactile_channels not in (3, 6):
            raise ConfigError("tactile_channels must be 3 (one sensor) or 6 (two stacked GelSight images)")
        if self.local_pe not in ("learned", "sinusoidal", "none"):
            raise ConfigError(f"unknown local_pe {self.local_pe!r}")
        if self.global_pe not in ("learned", "sinusoidal", "none"):
            raise ConfigError(f"unknown global_pe {self.global_pe!r}")
        if self.stem not in ("nonlinear", "linear", "none", "pe_after"):
            raise ConfigError(f"unknown stem {self.stem!r}")
        if self.modalities not in ("both", "visual", "tactile"):
            raise ConfigError(f"unknown modalities {self.modalities!r}")
        self._check_token_reduction()
        if self.depth < 1 or not self.heads:
            raise ConfigError("depth must be >= 1 and at least one head is needed")

    def _check_token_reduction(self) -> None:
        """tactile_keep, attentive_keep and merge_tokens: counts the sequence can afford."""
        if not 0 <= self.tactile_keep <= self.patches_per_modality:
            raise ConfigError(f"tactile_keep must be 0 (all) to {self.patches_per_modality}, not {self.tactile_keep}")
        if self.tactile_keep and (self.modalities != "both" or self.stem == "pe_after"):
            raise ConfigError("tactile_keep needs modalities='both' and a stem other than 'pe_after'")
        if self.attentive_keep and not (
            0 < self.attentive_keep <= self.tokens_kept - 1 and 0 <= self.attentive_from < self.depth
        ):
            raise ConfigError(
                f"attentive_keep must be at most the {self.tokens_kept - 1} tokens after CLS and attentive_from "
                f"a block 0-{self.depth - 1}"
            )
        if self.attentive_fuse and not 0 < self.attentive_keep < self.tokens_kept - 1:
            raise ConfigError(
                f"attentive_fuse needs attentive_keep 1-{self.tokens_kept - 2}: a token to fuse the others into "
                "and at least one other"
            )
        if self.merge_tokens and self.attentive_keep:
            raise ConfigError("merge_tokens and attentive_keep are two ways to shorten the sequence: choose one")
        if self.merge_tokens > self.max_merge_tokens():
            raise ConfigError(
                f"merge_tokens {self.merge_tokens} leaves no token to merge in the last block: at most "
                f"{self.max_merge_tokens()} for {self.tokens_kept} tokens and {self.depth} blocks"
            )

    @property
    def patches_per_modality(self) -> int:
        return (self.img_size // self.patch_size) ** 2

    @property
    def num_tokens(self) -> int:
        """Sequence length with CLS: 1 + Nv + Nt (393 at 224/16 with both streams)."""
        streams = 2 if self.modalities == "both" else 1
        return 1 + streams * self.patches_per_modality

    @property
    def tokens_kept(self) -> int:
        """Sequence length through the stem and the blocks: num_tokens less the pruned tactile patches."""
        pruned = self.patches_per_modality - self.tactile_keep if self.tactile_keep else 0
        return self.num_tokens - pruned

    @property
    def tokens_per_block(self) -> list[int]:
        """Tokens entering each block's attention: a merging block hands r fewer to the next."""
        return [self.tokens_kept - i * self.merge_tokens for i in range(self.depth)]

    def max_merge_tokens(self) -> int:
        """The largest merge_tokens that leaves the last block r tokens to merge besides CLS (the
        matching pairs every other token, CLS among them, with the rest)."""
        T, last = self.tokens_kept, self.depth - 1
        return max(r for r in range(T) if (T - last * r + 1) // 2 - 1 >= r)

    def flops_per_pair(self) -> float:
        """Approximate forward FLOPs (2 x multiply-adds) of one pair: patch embeddings, stem, encoder."""
        D, T, n = self.embed_dim, self.tokens_kept, self.patches_per_modality
        patch = 2 * n * D * self.patch_size**2 * (self.visual_channels + self.tactile_channels)
        stem = {
            "nonlinear": 4 * T * D * self.stem_hidden,
            "pe_after": 4 * T * D * self.stem_hidden,
            "linear": 2 * T * D * D,
            "none": 0,
        }[self.stem]

        def attention(t: int) -> int:
            return 2 * t * 4 * D * D + 4 * t * t * D

        def mlp(t: int) -> int:
            return 2 * t * 2 * D * int(D * self.mlp_ratio)

        blocks = 0
        after = 1 + self.attentive_keep + int(self.attentive_fuse)  # tokens after the pruning block
        for i, t in enumerate(self.tokens_per_block):
            if self.merge_tokens:
                blocks += attention(t) + mlp(t - self.merge_tokens)
            elif not self.attentive_keep or i < self.attentive_from:
                blocks += attention(T) + mlp(T)
            elif i == self.attentive_from:
                blocks += attention(T) + mlp(after)
            else:
                blocks += attention(after) + mlp(after)
        return float(patch + stem + blocks)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["heads"] = [list(h) for h in self.heads]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ViTaPEsConfig:
        d = dict(d)
        if "heads" in d:
            d["heads"] = tuple((str(n), int(k)) for n, k in d["heads"])
        return cls(**d)


# The paper's scaling table (Appendix, "Effect of encoder scale"), plus its supervised setting.
def minimal(**kw: Any) -> ViTaPEsConfig:
    return ViTaPEsConfig(preset="minimal", embed_dim=384, depth=3, num_heads=3, **kw)


def moderate(**kw: Any) -> ViTaPEsConfig:
    return ViTaPEsConfig(preset="moderate", embed_dim=384, depth=6, num_heads=6, **kw)


def balanced(**kw: Any) -> ViTaPEsConfig:
    return ViTaPEsConfig(preset="balanced", embed_dim=384, depth=12, num_heads=12, **kw)


def extended(**kw: Any) -> ViTaPEsConfig:
    return ViTaPEsConfig(preset="extended", embed_dim=768, depth=12, num_heads=12, **kw)


def supervised(**kw: Any) -> ViTaPEsConfig:
    return ViTaPEsConfig(preset="supervised", embed_dim=384, depth=6, num_heads=6, **kw)


def compact(**kw: Any) -> ViTaPEsConfig:
    """A small encoder for a shared CPU (the grasp bundle): D128 L3 h4 at 64x64, 16x16 patches."""
    base: dict[str, Any] = {"img_size": 64, "embed_dim": 128, "depth": 3, "num_heads": 4, "stem_hidden": 256}
    base.update(kw)
    return ViTaPEsConfig(preset="compact", **base)


def tiny(**kw: Any) -> ViTaPEsConfig:
    """For tests and CI smoke runs only: seconds, not hours."""
    base: dict[str, Any] = {
        "img_size": 32,
        "patch_size": 8,
        "embed_dim": 32,
        "depth": 2,
        "num_heads": 2,
        "stem_hidden": 64,
    }
    base.update(kw)
    return ViTaPEsConfig(preset="tiny", **base)


PRESETS = {f.__name__: f for f in (minimal, moderate, balanced, extended, supervised, compact, tiny)}


def preset(name: str, **kw: Any) -> ViTaPEsConfig:
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    return PRESETS[name](**kw)
