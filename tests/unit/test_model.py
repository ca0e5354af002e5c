"""The ViTaPEs method pinned down: stages, PE placement, permutation behaviour, presets, sizes."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from model_export import config
from model_export.model import PositionalEncoding, ViTaPEs, encoder_parameters

pytestmark = pytest.mark.torch  # imports torch (the model, the exporter)

SMALL = {"img_size": 32, "patch_size": 8}  # 16 patches per modality keeps tests fast

# Encoder parameters at 224/16 (heads excluded), against the paper's scaling table.
PAPER_PARAMS_M = {"minimal": 6.7, "moderate": 12.9, "balanced": 30.6, "extended": 90.7}
OURS_PARAMS_M = {"minimal": 6.81, "moderate": 12.13, "balanced": 22.78, "extended": 88.02, "supervised": 12.13}


@pytest.mark.parametrize("name", ["minimal", "moderate", "balanced", "extended", "supervised", "tiny"])
def test_every_preset_builds_and_runs(name: str) -> None:
    cfg = config.preset(name, **({} if name == "tiny" else SMALL))
    model = ViTaPEs(cfg).eval()
    v = torch.randn(2, 3, cfg.img_size, cfg.img_size)
    out = model(v, torch.randn_like(v))
    assert out["embedding"].shape == (2, cfg.embed_dim)
    assert out["category"].shape == (2, 20)
    assert out["hardness"].shape == (2, 2)
    assert out["texture"].shape == (2, 2)


@pytest.mark.parametrize("name", ["minimal", "moderate", "balanced", "extended", "supervised"])
def test_parameter_counts_match_the_readme_table(name: str) -> None:
    with torch.device("meta"):
        model = ViTaPEs(config.preset(name))
    assert encoder_parameters(model) / 1e6 == pytest.approx(OURS_PARAMS_M[name], abs=0.01)


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="multiple of patch_size"):
        config.ViTaPEsConfig(img_size=30, patch_size=8)
    with pytest.raises(ValueError, match="divisible by num_heads"):
        config.ViTaPEsConfig(embed_dim=10, num_heads=3)
    with pytest.raises(ValueError, match="tactile_channels"):
        config.ViTaPEsConfig(tactile_channels=4)
    with pytest.raises(ValueError, match="unknown preset"):
        config.preset("huge")


def test_supervised_default_is_the_papers_architecture() -> None:
    cfg = config.supervised()
    assert (cfg.embed_dim, cfg.depth, cfg.num_heads, cfg.img_size, cfg.patch_size, cfg.stem_hidden) == (
        384,
        6,
        6,
        224,
        16,
        768,
    )
    assert cfg.num_tokens == 1 + 196 + 196


def test_stem_is_linear_leakyrelu_linear_token_wise() -> None:
    model = ViTaPEs(config.tiny())
    stem = model.stem
    assert isinstance(stem, nn.Sequential)
    assert [type(m) for m in stem] == [nn.Linear, nn.LeakyReLU, nn.Linear]
    assert stem[0].in_features == 32
    assert stem[0].out_features == 64
    assert stem[2].out_features == 32


def _capture(model: ViTaPEs) -> dict[str, torch.Tensor]:
    seen: dict[str, torch.Tensor] = {}
    model.stem.register_forward_hook(lambda m, i, o: seen.update(stem_in=i[0].detach(), stem_out=o.detach()))
    model.blocks.register_forward_hook(lambda m, i, o: seen.update(enc_in=i[0].detach()))
    return seen


def test_local_pe_enters_before_g_and_global_pe_after_g() -> None:
    torch.manual_seed(0)
    model = ViTaPEs(config.tiny()).eval()
    seen = _capture(model)
    v, t = torch.randn(1, 3, 32, 32), torch.randn(1, 3, 32, 32)
    model(v, t)
    n = model.cfg.patches_per_modality
    # The stem's input is [CLS; patches + local PE] ...
    raw_v = model.patch_visual(v)
    raw_t = model.patch_tactile(t)
    torch.testing.assert_close(seen["stem_in"][:, 1 : 1 + n], raw_v + model.pe_visual.table)
    torch.testing.assert_close(seen["stem_in"][:, 1 + n :], raw_t + model.pe_tactile.table)
    # ... and the encoder's input is g(...) + global PE.
    torch.testing.assert_close(seen["enc_in"], seen["stem_out"] + model.pe_global.table)


def test_pe_after_g_ablation_moves_the_local_pe() -> None:
    torch.manual_seed(0)
    model = ViTaPEs(config.tiny(stem="pe_after")).eval()
    seen = _capture(model)
    v, t = torch.randn(1, 3, 32, 32), torch.randn(1, 3, 32, 32)
    model(v, t)
    n = model.cfg.patches_per_modality
    torch.testing.assert_close(seen["stem_in"][:, 1 : 1 + n], model.patch_visual(v))
    local = torch.cat([torch.zeros(1, 1, 32), model.pe_visual.table, model.pe_tactile.table], dim=1)
    torch.testing.assert_close(seen["enc_in"], seen["stem_out"] + local + model.pe_global.table)


def _swap_visual_patches(v: torch.Tensor, p: int, a: tuple[int, int], b: tuple[int, int]) -> torch.Tensor:
    out = v.clone()
    (ya, xa), (yb, xb) = a, b
    out[..., ya * p : (ya + 1) * p, xa * p : (xa + 1) * p] = v[..., yb * p : (yb + 1) * p, xb * p : (xb + 1) * p]
    out[..., yb * p : (yb + 1) * p, xb * p : (xb + 1) * p] = v[..., ya * p : (ya + 1) * p, xa * p : (xa + 1) * p]
    return out


def test_with_pes_swapping_two_visual_patches_changes_the_embedding() -> None:
    torch.manual_seed(0)
    model = ViTaPEs(config.tiny()).eval()
    v, t = torch.randn(1, 3, 32, 32), torch.randn(1, 3, 32, 32)
    with torch.no_grad():
        a = model(v, t)["embedding"]
        b = model(_swap_visual_patches(v, 8, (0, 0), (3, 2)), t)["embedding"]
    assert (a - b).abs().max() > 1e-3


def test_with_every_pe_off_the_encoder_is_permutation_equivariant() -> None:
    torch.manual_seed(0)
    model = ViTaPEs(config.tiny(local_pe="none", global_pe="none")).eval()
    v, t = torch.randn(1, 3, 32, 32), torch.randn(1, 3, 32, 32)
    with torch.no_grad():
        x = model.fuse(model.embed_visual(v), model.embed_tactile(t))
        perm = torch.cat([torch.zeros(1, dtype=torch.long), 1 + torch.randperm(x.shape[1] - 1)])
        out = model.encode(x)
        out_perm = model.encode(x[:, perm])
        # Equivariant token-wise, so the CLS embedding is invariant ...
        torch.testing.assert_close(out_perm, out[:, perm], atol=1e-5, rtol=1e-4)
        a = model(v, t)["embedding"]
        b = model(_swap_visual_patches(v, 8, (0, 0), (3, 2)), t)["embedding"]
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)  # ... and a patch swap changes nothing


@pytest.mark.parametrize("kind", ["learned", "sinusoidal", "none"])
def test_pe_kinds(kind: str) -> None:
    model = ViTaPEs(config.tiny(local_pe=kind, global_pe=kind))
    pe = model.pe_visual
    assert isinstance(pe, PositionalEncoding)
    learned = isinstance(pe.table, nn.Parameter)
    assert learned == (kind == "learned")
    if kind == "none":
        assert torch.count_nonzero(pe.table) == 0
        assert torch.count_nonzero(model.pe_global.table) == 0
    if kind == "sinusoidal":
        assert torch.count_nonzero(pe.table) > 0


def test_sinusoid_scale_multiplies_both_fixed_tables() -> None:
    plain = ViTaPEs(config.tiny(local_pe="sinusoidal", global_pe="sinusoidal"))
    scaled = ViTaPEs(config.tiny(local_pe="sinusoidal", global_pe="sinusoidal", sinusoid_scale=0.028))
    for name in ("pe_visual", "pe_tactile", "pe_global"):
        torch.testing.assert_close(getattr(scaled, name).table, 0.028 * getattr(plain, name).table)


@pytest.mark.parametrize(("stem", "kind"), [("linear", nn.Linear), ("none", nn.Identity)])
def test_stem_ablations(stem: str, kind: type) -> None:
    assert isinstance(ViTaPEs(config.tiny(stem=stem)).stem, kind)


def test_six_channel_tactile_for_two_stacked_gelsight_images() -> None:
    model = ViTaPEs(config.tiny(tactile_channels=6)).eval()
    out = model(torch.randn(2, 3, 32, 32), torch.randn(2, 6, 32, 32))
    assert out["embedding"].shape == (2, 32)


@pytest.mark.parametrize("modalities", ["visual", "tactile"])
def test_single_modality_ablation_ignores_the_other_stream(modalities: str) -> None:
    torch.manual_seed(0)
    model = ViTaPEs(config.tiny(modalities=modalities)).eval()
    v, t = torch.randn(1, 3, 32, 32), torch.randn(1, 3, 32, 32)
    with torch.no_grad():
        a = model(v, t)["embedding"]
        b = (
            model(v, torch.randn_like(t))["embedding"]
            if modalities == "visual"
            else model(torch.randn_like(v), t)["embedding"]
        )
    torch.testing.assert_close(a, b)
    assert model.cfg.num_tokens == 1 + 16


@pytest.mark.parametrize("channels", [3, 6])
def test_bf16_autocast_forward_agrees_with_fp32(channels: int) -> None:
    # Training runs under bf16 autocast and the exported model in fp32: they must compute the same
    # function. torch 2.13's CPU bf16 convolution breaks the 6-channel patch embedding (model.PatchEmbed).
    torch.manual_seed(0)
    model = ViTaPEs(config.compact(tactile_channels=channels, heads=(("grasp", 2),))).eval()
    v, t = torch.randn(8, 3, 64, 64), torch.randn(8, channels, 64, 64)
    with torch.no_grad():
        full = model(v, t)["embedding"]
        with torch.autocast("cpu", dtype=torch.bfloat16):
            half = model(v, t)["embedding"].float()
    cosine = torch.nn.functional.cosine_similarity(full, half, dim=1)
    assert cosine.min() > 0.99, cosine
