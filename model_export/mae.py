"""MAE pretraining of the ViTaPEs encoder (the paper's SSL): mask 75% of the joint patch tokens,
encode the visible ones, reconstruct both modalities' patches with a light decoder.
"""

from __future__ import annotations

import torch
from torch import nn

from model_export.config import ViTaPEsConfig
from model_export.model import Block, ViTaPEs


def patchify(x: torch.Tensor, p: int) -> torch.Tensor:
    """(B, C, H, W) -> (B, N, p*p*C), patches in the order the patch embedding uses."""
    B, C, H, W = x.shape
    x = x.reshape(B, C, H // p, p, W // p, p).permute(0, 2, 4, 3, 5, 1)
    return x.reshape(B, (H // p) * (W // p), p * p * C)


def random_masking(x: torch.Tensor, mask_ratio: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Keep a random (1 - mask_ratio) of the tokens of x (B, N, D).

    Returns the kept tokens (B, K, D), the mask (B, N) with 1 = masked, and ids_restore (B, N).
    """
    B, N, D = x.shape
    keep = max(1, int(round(N * (1 - mask_ratio))))
    ids_shuffle = torch.argsort(torch.rand(B, N, device=x.device), dim=1)
    ids_restore = torch.argsort(ids_shuffle, dim=1)
    ids_keep = ids_shuffle[:, :keep]
    kept = torch.gather(x, 1, ids_keep[..., None].expand(-1, -1, D))
    mask = torch.ones(B, N, device=x.device)
    mask[:, :keep] = 0
    return kept, torch.gather(mask, 1, ids_restore), ids_restore


class MaskedAutoencoder(nn.Module):
    def __init__(
        self,
        cfg: ViTaPEsConfig,
        mask_ratio: float = 0.75,
        decoder_dim: int = 192,
        decoder_depth: int = 2,
        decoder_heads: int = 3,
    ) -> None:
        super().__init__()
        if cfg.modalities != "both":
            raise ValueError("MAE pretraining reconstructs both modalities: use modalities='both'")
        self.cfg, self.mask_ratio = cfg, mask_ratio
        self.encoder = ViTaPEs(cfg)
        n = cfg.patches_per_modality
        self.decoder_embed = nn.Linear(cfg.embed_dim, decoder_dim)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, decoder_dim))
        self.decoder_pe = nn.Parameter(torch.zeros(1, 1 + 2 * n, decoder_dim))
        self.decoder = nn.Sequential(*[Block(decoder_dim, decoder_heads, 4.0, 0.0) for _ in range(decoder_depth)])
        self.decoder_norm = nn.LayerNorm(decoder_dim, eps=1e-6)
        p = cfg.patch_size
        self.predict_visual = nn.Linear(decoder_dim, p * p * cfg.visual_channels)
        self.predict_tactile = nn.Linear(decoder_dim, p * p * cfg.tactile_channels)
        nn.init.trunc_normal_(self.mask_token, std=0.02)
        nn.init.trunc_normal_(self.decoder_pe, std=0.02)

    def forward_encoder(
        self, visual: torch.Tensor, tactile: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        enc = self.encoder
        x = enc.fuse(enc.embed_visual(visual), enc.embed_tactile(tactile))  # (B, 1+N, D)
        kept, mask, ids_restore = random_masking(x[:, 1:], self.mask_ratio)
        latent = enc.encode(torch.cat([x[:, :1], kept], dim=1))  # (B, 1+K, D)
        return latent, mask, ids_restore

    def forward_decoder(self, latent: torch.Tensor, ids_restore: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.decoder_embed(latent)
        B, N = ids_restore.shape
        masks = self.mask_token.expand(B, N + 1 - x.shape[1], -1)
        tokens = torch.cat([x[:, 1:], masks], dim=1)
        tokens = torch.gather(tokens, 1, ids_restore[..., None].expand(-1, -1, x.shape[2]))
        x = self.decoder_norm(self.decoder(torch.cat([x[:, :1], tokens], dim=1) + self.decoder_pe))
        n = self.cfg.patches_per_modality
        return self.predict_visual(x[:, 1 : 1 + n]), self.predict_tactile(x[:, 1 + n :])

    def forward(self, visual: torch.Tensor, tactile: torch.Tensor) -> torch.Tensor:
        """Mean squared error on masked patches, each target patch normalised (MAE's norm_pix_loss)."""
        latent, mask, ids_restore = self.forward_encoder(visual, tactile)
        pred_v, pred_t = self.forward_decoder(latent, ids_restore)
        p = self.cfg.patch_size
        losses = []
        n = self.cfg.patches_per_modality
        for predicted, image, m in ((pred_v, visual, mask[:, :n]), (pred_t, tactile, mask[:, n:])):
            target = patchify(image, p)
            mean, var = target.mean(-1, keepdim=True), target.var(-1, keepdim=True)
            target = (target - mean) / (var + 1e-6).sqrt()
            per_patch = ((predicted.float() - target) ** 2).mean(-1)
            losses.append((per_patch * m).sum() / m.sum().clamp(min=1))
        return (losses[0] + losses[1]) / 2
