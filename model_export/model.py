"""ViTaPEs: visuotactile ViT with modality-specific local PEs, a token-wise stem g and a global PE.

    X_v = P_v(V) + PE_v,  X_t = P_t(T) + PE_t                  (B, N, D) each, N = (img/patch)^2
    X   = [CLS; X_v; X_t]                                      (B, 1+2N, D)
    X   = g(X) + PE_global,  g = Linear(D,768) -> LeakyReLU -> Linear(768,D), token-wise
    Z   = LayerNorm(Encoder_L(X));  embedding = Z[:, 0];  logits_k = Head_k(embedding)

Written for export: no data-dependent control flow in forward, attention spelled out as
q, k, v -> matmul -> divide -> softmax -> matmul (the pattern ONNX Runtime's transformer fuser recognises).
Switched-off ablation parts are nn.Identity or zero buffers, never an `if` on tensor values.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from model_export.config import PEKind, ViTaPEsConfig


def sincos_2d(grid: int, dim: int) -> torch.Tensor:
    """Fixed 2-D sine-cosine PE (MAE style) for a grid x grid patch layout -> (grid*grid, dim)."""
    if dim % 4:
        raise ValueError("sinusoidal 2-D PE needs embed_dim divisible by 4")
    ys, xs = torch.meshgrid(
        torch.arange(grid, dtype=torch.float32), torch.arange(grid, dtype=torch.float32), indexing="ij"
    )
    return torch.cat([sincos_1d(ys.flatten(), dim // 2), sincos_1d(xs.flatten(), dim // 2)], dim=1)


def sincos_1d(positions: torch.Tensor, dim: int) -> torch.Tensor:
    """Transformer sine-cosine PE of the given positions -> (len(positions), dim)."""
    freqs = 1.0 / (10000 ** (torch.arange(dim // 2, dtype=torch.float32) / (dim // 2)))
    angles = positions[:, None] * freqs[None, :]
    return torch.cat([angles.sin(), angles.cos()], dim=1)


class PositionalEncoding(nn.Module):
    """Adds a (1, n, dim) table: learned parameter, fixed sinusoid buffer, or zeros (switched off)."""

    def __init__(self, kind: PEKind, n: int, dim: int, sinusoid: torch.Tensor | None = None) -> None:
        super().__init__()
        self.kind = kind
        if kind == "learned":
            self.table = nn.Parameter(torch.zeros(1, n, dim))
            nn.init.trunc_normal_(self.table, std=0.02)
        else:
            fixed = sinusoid if kind == "sinusoidal" else torch.zeros(n, dim)
            assert fixed is not None
            self.register_buffer("table", fixed.reshape(1, n, dim).clone(), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.table


class PatchEmbed(nn.Module):
    """(B, C, H, W) -> (B, N, D): non-overlapping patches, one linear map (as a strided conv)."""

    def __init__(self, channels: int, patch: int, dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(channels, dim, kernel_size=patch, stride=patch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.is_autocast_enabled(x.device.type):
            # In fp32 even under bf16 autocast: torch 2.13's CPU bf16 convolution returns garbage
            # for 6 input channels (two stacked tactile sensors) with these patch-sized kernels
            # (relative error 1.09 against fp32; 3 channels: 0.003), so a grasp model trained with
            # autocast learned from noise and answered differently in fp32 (ONNX). The patch
            # embedding is a sliver of the model's compute. tests/unit/test_model.py checks it.
            with torch.autocast(x.device.type, enabled=False):
                return self.proj(x.float()).flatten(2).transpose(1, 2)
        return self.proj(x).flatten(2).transpose(1, 2)


def make_stem(cfg: ViTaPEsConfig) -> nn.Module:
    """The token-wise projection g applied to the joint sequence."""
    if cfg.stem in ("nonlinear", "pe_after"):
        return nn.Sequential(
            nn.Linear(cfg.embed_dim, cfg.stem_hidden),
            nn.LeakyReLU(cfg.leaky_slope),
            nn.Linear(cfg.stem_hidden, cfg.embed_dim),
        )
    if cfg.stem == "linear":
        return nn.Linear(cfg.embed_dim, cfg.embed_dim)
    return nn.Identity()


class Attention(nn.Module):
    """Multi-head self-attention with separate q, k, v projections and the scale as a division:
    the exact graph ONNX Runtime's transformer optimizer fuses into one Attention operator."""

    def __init__(self, dim: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.heads = heads
        self.head_dim = dim // heads
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.v = nn.Linear(dim, dim)
        self.proj = nn.Linear(dim, dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.attend(x)[0]

    def attend(
        self, x: torch.Tensor, log_size: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> (the attention's output, (B, h, N, N) attention weights, (B, h, d, N) keys).
        `log_size` (B, N, 1): ToMe's proportional attention, log of the tokens each merged
        token stands for, added to the logits so that a merged token weighs as its members did."""
        B, N, D = x.shape
        h, d = self.heads, self.head_dim
        q = self.q(x).reshape(B, N, h, d).transpose(1, 2)  # (B, h, N, d)
        k = self.k(x).reshape(B, N, h, d).permute(0, 2, 3, 1)  # (B, h, d, N)
        v = self.v(x).reshape(B, N, h, d).transpose(1, 2)  # (B, h, N, d)
        logits = (q @ k) / math.sqrt(d)  # (B, h, N, N)
        if log_size is not None:
            logits = logits + log_size.transpose(1, 2).unsqueeze(1)
        attn = self.drop(logits.softmax(dim=-1))
        out = (attn @ v).transpose(1, 2).reshape(B, N, D)
        return self.drop(self.proj(out)), attn, k


def merge_similar(x: torch.Tensor, size: torch.Tensor, keys: torch.Tensor, r: int) -> tuple[torch.Tensor, torch.Tensor]:
    """ToMe's bipartite soft matching: (B, N, D) tokens -> (B, N - r, D), CLS kept first.

    Tokens alternate into sets A (CLS among them) and B; each A token's most similar B token (key
    cosine) is its partner, and the r A tokens with the most similar partners are averaged into
    them, weighted by `size` (B, N, 1), the tokens each one already stands for. Sorts with a
    constant count (ONNX TopK) and a scatter-add: static shapes.
    """
    keys = keys / keys.norm(dim=-1, keepdim=True)
    a, b = keys[:, ::2], keys[:, 1::2]
    scores = a @ b.transpose(1, 2)  # (B, Na, Nb)
    protect = torch.zeros(1, scores.shape[1], 1, dtype=scores.dtype, device=scores.device)
    protect[:, 0] = -1e4  # CLS is never merged away (cosines lie in [-1, 1])
    best, partner = (scores + protect).max(dim=-1)  # (B, Na)
    order = best.argsort(dim=-1, descending=True).unsqueeze(-1)  # (B, Na, 1)
    merged, kept = order[:, :r], order[:, r:].sort(dim=1).values  # sorted: CLS (A's 0) stays first
    into = partner.unsqueeze(-1).gather(1, merged)  # (B, r, 1) the partners in B

    def combine(t: torch.Tensor) -> torch.Tensor:
        ta, tb = t[:, ::2], t[:, 1::2]
        width = t.shape[2]
        tb = tb.scatter_add(1, into.expand(-1, -1, width), ta.gather(1, merged.expand(-1, -1, width)))
        return torch.cat([ta.gather(1, kept.expand(-1, -1, width)), tb], dim=1)

    weighted, size = combine(x * size), combine(size)
    return weighted / size, size


class Block(nn.Module):
    """Pre-norm transformer block: x + MHSA(LN(x)), then x + MLP(LN(x)) with GELU."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, dropout: float) -> None:
        super().__init__()
        hidden = int(dim * mlp_ratio)
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, heads, dropout)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = nn.Sequential(
            nn.Linear(dim, hidden), nn.GELU(), nn.Dropout(dropout), nn.Linear(hidden, dim), nn.Dropout(dropout)
        )

    def forward(self, x: torch.Tensor, log_size: torch.Tensor | None = None) -> torch.Tensor:
        """`log_size`: proportional attention (Attention.attend), after a block that fused tokens."""
        x = x + self.attn.attend(self.norm1(x), log_size)[0]
        return x + self.mlp(self.norm2(x))

    def forward_keeping(
        self, x: torch.Tensor, keep: int, fuse: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """forward(), but only CLS and the `keep` tokens CLS attends to most (averaged over heads)
        go on to the MLP and the later blocks (EViT's attentive tokens). TopK with a constant
        `keep`: static shapes.

        fuse: EViT's fused token too. The tokens not kept are averaged into one, weighted by CLS's
        attention to them, and appended last; the returned (1, keep + 2, 1) log sizes let the later
        blocks attend to it as to the tokens it stands for (else None: no token stands for more)."""
        out, attn, _ = self.attn.attend(self.norm1(x))
        x = x + out
        cls_attention = attn[:, :, 0, 1:].mean(dim=1)  # (B, N - 1)
        # CLS excluded; to fuse, every token in order (a TopK of all N - 1)
        order = cls_attention.argsort(dim=1, descending=True) if fuse else cls_attention.topk(keep, dim=1).indices
        kept = order[:, :keep] + 1  # (B, keep)
        width = x.shape[2]
        x_kept = torch.cat([x[:, :1], x.gather(1, kept.unsqueeze(-1).expand(-1, -1, width))], dim=1)
        log_size = None
        if fuse:
            dropped = order[:, keep:]  # (B, rest)
            weight = cls_attention.gather(1, dropped).unsqueeze(-1)  # (B, rest, 1)
            members = x.gather(1, (dropped + 1).unsqueeze(-1).expand(-1, -1, width))
            fused = (members * weight).sum(dim=1, keepdim=True) / weight.sum(dim=1, keepdim=True)
            x_kept = torch.cat([x_kept, fused], dim=1)
            # log(1) for CLS and the kept tokens, log(N - 1 - keep) for the fused one (in the graph:
            # the count is a shape when exported)
            log_count = torch.ones_like(weight[:1]).sum(dim=1, keepdim=True).log()  # (1, 1, 1)
            log_size = torch.cat([torch.zeros_like(x_kept[:1, :-1, :1]), log_count], dim=1)
        return x_kept + self.mlp(self.norm2(x_kept)), log_size

    def forward_merging(self, x: torch.Tensor, size: torch.Tensor, r: int) -> tuple[torch.Tensor, torch.Tensor]:
        """forward(), with ToMe's merge of r tokens between the attention and the MLP; `size`
        (B, N, 1) counts the tokens each token stands for (proportional attention)."""
        out, _, keys = self.attn.attend(self.norm1(x), size.log())
        x, size = merge_similar(x + out, size, keys.mean(dim=1).transpose(1, 2), r)  # keys (B, N, d)
        return x + self.mlp(self.norm2(x)), size


class ViTaPEs(nn.Module):
    def __init__(self, cfg: ViTaPEsConfig) -> None:
        super().__init__()
        self.cfg = cfg
        D, n, grid = cfg.embed_dim, cfg.patches_per_modality, cfg.img_size // cfg.patch_size
        local_sin = cfg.sinusoid_scale * sincos_2d(grid, D) if cfg.local_pe == "sinusoidal" else None
        self.patch_visual = PatchEmbed(cfg.visual_channels, cfg.patch_size, D)
        self.patch_tactile = PatchEmbed(cfg.tactile_channels, cfg.patch_size, D)
        self.pe_visual = PositionalEncoding(cfg.local_pe, n, D, local_sin)
        self.pe_tactile = PositionalEncoding(cfg.local_pe, n, D, local_sin)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, D))
        self.stem = make_stem(cfg)
        global_sin = (
            cfg.sinusoid_scale * sincos_1d(torch.arange(cfg.num_tokens, dtype=torch.float32), D)
            if cfg.global_pe == "sinusoidal"
            else None
        )
        self.pe_global = PositionalEncoding(cfg.global_pe, cfg.num_tokens, D, global_sin)
        self.blocks = nn.Sequential(*[Block(D, cfg.num_heads, cfg.mlp_ratio, cfg.dropout) for _ in range(cfg.depth)])
        self.norm = nn.LayerNorm(D, eps=1e-6)
        if cfg.tactile_keep:
            # The tactile input's normalisation, to undo it before measuring a patch's energy: the
            # difference frame's zero is `mean`, not 0, in the normalised input. Set from the
            # training data's spec by set_tactile_normalisation; stored with the weights.
            self.register_buffer("tactile_mean", torch.zeros(1, cfg.tactile_channels, 1, 1))
            self.register_buffer("tactile_std", torch.ones(1, cfg.tactile_channels, 1, 1))
        self.heads = nn.ModuleDict({name: nn.Linear(D, k) for name, k in cfg.heads})
        self._init_weights()

    def _init_weights(self) -> None:
        nn.init.trunc_normal_(self.cls_token, std=0.02)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.Conv2d):
                w = m.weight.data
                nn.init.xavier_uniform_(w.view(w.shape[0], -1))
                nn.init.zeros_(m.bias)

    def set_tactile_normalisation(self, mean: Sequence[float], std: Sequence[float]) -> None:
        """The tactile input's per-channel mean and std (its InputSpec), used by the token pruning."""
        if self.cfg.tactile_keep:
            shape = (1, self.cfg.tactile_channels, 1, 1)
            channels = self.cfg.tactile_channels
            self.tactile_mean.copy_(torch.tensor(list(mean) * (channels // len(mean))).reshape(shape))
            self.tactile_std.copy_(torch.tensor(list(std) * (channels // len(std))).reshape(shape))

    # -- stages ---------------------------------------------------------------------------------
    def contact_patches(self, tactile: torch.Tensor) -> torch.Tensor:
        """(B, Ct, H, W) normalised tactile input -> (B, K) indices of its K most energetic patches.

        A patch's energy is the mean square of the difference frame (frame minus the no-contact
        frame, the normalisation undone) over its pixels and channels: near zero away from the
        contact. TopK with a constant K keeps every shape static in the exported graph.
        """
        diff = tactile * self.tactile_std + self.tactile_mean
        energy = nn.functional.avg_pool2d((diff * diff).mean(dim=1, keepdim=True), self.cfg.patch_size)
        return energy.flatten(1).topk(self.cfg.tactile_keep, dim=1).indices

    def _local(self, pe: PositionalEncoding, x: torch.Tensor) -> torch.Tensor:
        # With stem="pe_after" the local PEs are added in fuse(), after g.
        return x if self.cfg.stem == "pe_after" else pe(x)

    def embed_visual(self, visual: torch.Tensor) -> torch.Tensor:
        """(B, Cv, H, W) -> (B, Nv, D) patch tokens, local visual PE added."""
        return self._local(self.pe_visual, self.patch_visual(visual))

    def embed_tactile(self, tactile: torch.Tensor) -> torch.Tensor:
        """(B, Ct, H, W) -> (B, Nt, D) patch tokens, local tactile PE added."""
        return self._local(self.pe_tactile, self.patch_tactile(tactile))

    def fuse(self, xv: torch.Tensor, xt: torch.Tensor) -> torch.Tensor:
        """Token-axis concat, CLS prepended, stem g token-wise, global PE -> (B, 1+N, D)."""
        streams = {"both": [xv, xt], "visual": [xv], "tactile": [xt]}[self.cfg.modalities]
        cls = self.cls_token.expand(xv.shape[0], -1, -1)  # (B, 1, D)
        x = self.stem(torch.cat([cls, *streams], dim=1))  # (B, 1+N, D)
        if self.cfg.stem == "pe_after":
            zero_cls = torch.zeros_like(x[:, :1])
            local = {
                "both": [self.pe_visual.table, self.pe_tactile.table],
                "visual": [self.pe_visual.table],
                "tactile": [self.pe_tactile.table],
            }
            x = x + torch.cat([zero_cls, *(t.expand(x.shape[0], -1, -1) for t in local[self.cfg.modalities])], dim=1)
        return self.pe_global(x)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """(B, T, D) -> (B, T, D) through the pre-norm encoder and the final LayerNorm."""
        keep, start = self.cfg.attentive_keep, self.cfg.attentive_from
        if self.cfg.merge_tokens:
            size = torch.ones_like(x[..., :1])  # (B, T, 1)
            for block in self.blocks:
                x, size = block.forward_merging(x, size, self.cfg.merge_tokens)
            return self.norm(x)
        if not keep:
            return self.norm(self.blocks(x))
        log_size = None
        for i, block in enumerate(self.blocks):
            if i == start:
                x, log_size = block.forward_keeping(x, keep, self.cfg.attentive_fuse)
            else:
                x = block(x, log_size)
        return self.norm(x)

    def fuse_kept(self, xv: torch.Tensor, xt: torch.Tensor, kept: torch.Tensor) -> torch.Tensor:
        """fuse() over the tactile tokens at `kept` (B, K) alone, each with its own global PE."""
        B, D, n = xv.shape[0], xv.shape[2], xv.shape[1]
        xt = xt.gather(1, kept.unsqueeze(-1).expand(-1, -1, D))  # (B, K, D)
        x = self.stem(torch.cat([self.cls_token.expand(B, -1, -1), xv, xt], dim=1))  # (B, 1+N+K, D)
        table = self.pe_global.table  # (1, 1+2N, D)
        pe = torch.cat([table[:, : 1 + n].expand(B, -1, -1), table[0, 1 + n :][kept]], dim=1)
        return x + pe

    def forward_features(self, visual: torch.Tensor, tactile: torch.Tensor) -> torch.Tensor:
        """-> (B, D) CLS embedding (not normalised)."""
        xv, xt = self.embed_visual(visual), self.embed_tactile(tactile)
        kept = self.contact_patches(tactile) if self.cfg.tactile_keep else None
        x = self.fuse(xv, xt) if kept is None else self.fuse_kept(xv, xt, kept)
        return self.encode(x)[:, 0]

    def head(self, embedding: torch.Tensor) -> dict[str, torch.Tensor]:
        return {name: layer(embedding) for name, layer in self.heads.items()}

    def forward(self, visual: torch.Tensor, tactile: torch.Tensor) -> dict[str, torch.Tensor]:
        emb = self.forward_features(visual, tactile)
        return {"embedding": emb, **self.head(emb)}


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def encoder_parameters(model: ViTaPEs) -> int:
    """Parameters of the encoder alone (everything but the task heads)."""
    return count_parameters(model) - count_parameters(model.heads)


__all__ = ["ViTaPEs", "count_parameters", "encoder_parameters", "sincos_1d", "sincos_2d"]
