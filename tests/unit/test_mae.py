from __future__ import annotations

import pytest
import torch

from model_export.config import tiny
from model_export.mae import MaskedAutoencoder, patchify, random_masking

pytestmark = pytest.mark.torch  # imports torch (the model, the exporter)


def test_random_masking_keeps_a_quarter_and_restores_order() -> None:
    x = torch.arange(2 * 32 * 4, dtype=torch.float32).reshape(2, 32, 4)
    kept, mask, ids_restore = random_masking(x, 0.75)
    assert kept.shape == (2, 8, 4)
    assert mask.sum(1).tolist() == [24.0, 24.0]
    # unmasked positions hold exactly the kept tokens
    for b in range(2):
        torch.testing.assert_close(x[b][mask[b] == 0].sort(0).values, kept[b].sort(0).values)
    assert ids_restore.shape == (2, 32)


def test_patchify_order_matches_the_patch_embedding() -> None:
    img = torch.randn(1, 3, 16, 16)
    patches = patchify(img, 8)
    assert patches.shape == (1, 4, 8 * 8 * 3)
    torch.testing.assert_close(patches[0, 1].reshape(8, 8, 3).permute(2, 0, 1), img[0, :, 0:8, 8:16])


def test_mae_loss_falls_on_a_tiny_batch() -> None:
    torch.manual_seed(0)
    mae = MaskedAutoencoder(tiny(), mask_ratio=0.75, decoder_dim=32, decoder_depth=1, decoder_heads=2)
    v, t = torch.randn(4, 3, 32, 32), torch.randn(4, 3, 32, 32)
    v = v + torch.linspace(-1, 1, 32)[None, None, None, :]  # give patches some structure to learn
    opt = torch.optim.AdamW(mae.parameters(), lr=3e-3)
    losses = []
    for _ in range(30):
        torch.manual_seed(1)  # same mask each step: the loss must fall on a fixed problem
        loss = mae(v, t)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.8 * losses[0], losses
