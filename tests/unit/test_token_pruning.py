"""Contact-aware tactile token pruning (config.tactile_keep), pruning in later blocks, token merging
(ToMe) and distillation from a teacher."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from model_export.config import minimal, tiny
from model_export.model import Block, ViTaPEs, merge_similar
from model_export.training.distill import Teacher, distillation_loss, embedding_loss
from model_export.training.loop import supervised_loss

pytestmark = pytest.mark.torch

MEAN, STD = [-0.01, -0.01, -0.005], [0.05, 0.045, 0.047]


def _pruned(model: ViTaPEs, keep: int) -> ViTaPEs:
    pruned = ViTaPEs(dataclasses.replace(model.cfg, tactile_keep=keep))
    pruned.load_state_dict(model.state_dict(), strict=False)
    pruned.set_tactile_normalisation(MEAN, STD)
    return pruned.eval()


def _contact_frame(cfg_size: int, patch: int, touched: list[tuple[int, int]]) -> torch.Tensor:
    """A normalised tactile input whose difference frame is zero but at the `touched` patches."""
    diff = torch.zeros(1, 3, cfg_size, cfg_size)
    for row, col in touched:
        diff[..., row * patch : (row + 1) * patch, col * patch : (col + 1) * patch] = 0.2
    return (diff - torch.tensor(MEAN).reshape(1, 3, 1, 1)) / torch.tensor(STD).reshape(1, 3, 1, 1)


def test_keeping_every_patch_is_the_unpruned_model() -> None:
    """Attention is permutation-equivariant and each kept token carries its own PEs: keeping all 196
    patches (in energy order) gives the full model's answer."""
    torch.manual_seed(0)
    model = ViTaPEs(minimal()).eval()
    v, t = torch.randn(2, 3, 224, 224), torch.randn(2, 3, 224, 224)
    with torch.no_grad():
        full, kept = model(v, t), _pruned(model, 196)(v, t)
    for name in full:
        torch.testing.assert_close(kept[name], full[name], atol=2e-5, rtol=1e-4)


def test_keeping_every_attentive_token_is_the_unpruned_model() -> None:
    torch.manual_seed(3)
    model = ViTaPEs(minimal()).eval()
    every = ViTaPEs(minimal(attentive_keep=392, attentive_from=1)).eval()
    every.load_state_dict(model.state_dict())
    v, t = torch.randn(2, 3, 224, 224), torch.randn(2, 3, 224, 224)
    with torch.no_grad():
        torch.testing.assert_close(every(v, t)["embedding"], model(v, t)["embedding"], atol=2e-5, rtol=1e-4)


def test_later_blocks_carry_only_the_kept_tokens() -> None:
    cfg = tiny(attentive_keep=3, attentive_from=0)
    assert cfg.flops_per_pair() < tiny().flops_per_pair()
    model = ViTaPEs(cfg).eval()
    seen: list[int] = []
    model.blocks[1].register_forward_pre_hook(lambda _m, args: seen.append(args[0].shape[1]))
    with torch.no_grad():
        out = model(torch.randn(2, 3, 32, 32), torch.randn(2, 3, 32, 32))
    assert seen == [1 + 3]
    assert out["embedding"].shape == (2, cfg.embed_dim)


def test_a_fused_token_of_equal_tokens_changes_no_answer() -> None:
    """EViT's fused token with proportional attention: when the tokens pruning drops are all equal,
    their average, attended to as the tokens it stands for, gives CLS the unpruned model's answer;
    dropping them alone does not."""
    torch.manual_seed(6)
    first, second = Block(16, 2, 2.0, 0.0).eval(), Block(16, 2, 2.0, 0.0).eval()
    x = torch.randn(1, 9, 16)
    x[:, 2:] = x[:, 1:2]  # every token after CLS is the same token
    with torch.no_grad():
        full = second(first(x))
        fused, log_size = first.forward_keeping(x, keep=3, fuse=True)
        dropped, none = first.forward_keeping(x, keep=3)
        after_fused, after_dropped = second(fused, log_size), second(dropped)
    assert fused.shape[1] == 1 + 3 + 1
    assert dropped.shape[1] == 1 + 3
    assert none is None
    assert log_size is not None
    torch.testing.assert_close(log_size[0, :, 0].exp(), torch.tensor([1.0, 1, 1, 1, 5]))
    torch.testing.assert_close(after_fused[:, 0], full[:, 0], atol=1e-5, rtol=1e-4)
    assert (after_dropped[:, 0] - full[:, 0]).abs().max() > 1e-3


def test_the_fused_token_goes_through_the_later_blocks_and_is_checked() -> None:
    cfg = tiny(attentive_keep=3, attentive_from=0, attentive_fuse=True)
    assert tiny(attentive_keep=3, attentive_from=0).flops_per_pair() < cfg.flops_per_pair() < tiny().flops_per_pair()
    model = ViTaPEs(cfg).eval()
    seen: list[int] = []
    model.blocks[1].register_forward_pre_hook(lambda _m, args: seen.append(args[0].shape[1]))
    with torch.no_grad():
        model(torch.randn(2, 3, 32, 32), torch.randn(2, 3, 32, 32))
    assert seen == [1 + 3 + 1]
    with pytest.raises(ValueError, match="attentive_fuse needs"):
        tiny(attentive_fuse=True)
    with pytest.raises(ValueError, match="attentive_fuse needs"):
        tiny(attentive_keep=32, attentive_from=0, attentive_fuse=True)  # 32 of 32: nothing left to fuse


def test_the_command_line_refuses_a_pruning_the_architecture_cannot_afford(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A bad count exits 2 with the reason on stderr, not a traceback (the data is never read: the
    config is built from the flags first)."""
    from model_export.__main__ import main

    with pytest.raises(SystemExit) as exited:
        main(
            [
                "train",
                "--data",
                str(tmp_path),
                "--out",
                str(tmp_path / "out"),
                "--preset",
                "minimal",
                "--attentive-fuse",
            ]
        )
    assert exited.value.code == 2
    err = capsys.readouterr().err
    assert "python -m model_export train: attentive_fuse needs attentive_keep" in err
    assert "Traceback" not in err


def test_the_touched_patches_are_the_ones_kept() -> None:
    model = _pruned(ViTaPEs(tiny()), 2)  # 32 px, 8 px patches: a 4 x 4 grid
    kept = model.contact_patches(_contact_frame(32, 8, [(0, 3), (2, 1)]))
    assert sorted(kept[0].tolist()) == [0 * 4 + 3, 2 * 4 + 1]


def test_pruned_tokens_do_not_reach_the_answer() -> None:
    """What lies in a patch that is not kept changes nothing; in a kept one it does."""
    torch.manual_seed(1)
    model = _pruned(ViTaPEs(tiny()), 2)
    v, t = torch.randn(1, 3, 32, 32), _contact_frame(32, 8, [(0, 0), (3, 3)])
    quiet = t.clone()
    quiet[..., 8:16, 8:16] += 1e-3  # an untouched patch, still below the kept ones' energy
    loud = t.clone()
    loud[..., 0:8, 0:8] += 0.5  # a kept patch
    with torch.no_grad():
        base, same, other = (model(v, x)["embedding"] for x in (t, quiet, loud))
    torch.testing.assert_close(same, base)
    assert (other - base).abs().max() > 1e-3


def test_the_config_refuses_what_pruning_cannot_do() -> None:
    with pytest.raises(ValueError, match="tactile_keep must be"):
        tiny(tactile_keep=17)
    with pytest.raises(ValueError, match="attentive_keep must be"):
        tiny(attentive_keep=4, attentive_from=2)
    with pytest.raises(ValueError, match="modalities='both'"):
        tiny(tactile_keep=4, modalities="visual")
    assert tiny(tactile_keep=4).tokens_kept == 1 + 16 + 4
    assert minimal(tactile_keep=49).flops_per_pair() < 0.65 * minimal().flops_per_pair()


def test_merging_keeps_cls_first_and_counts_every_token() -> None:
    torch.manual_seed(4)
    x, keys = torch.randn(2, 11, 8), torch.randn(2, 11, 4)
    merged, size = merge_similar(x, torch.ones(2, 11, 1), keys, r=3)
    assert merged.shape == (2, 8, 8)
    assert size.shape == (2, 8, 1)
    torch.testing.assert_close(merged[:, 0], x[:, 0])  # CLS is never merged away
    assert size[:, 0].eq(1).all()
    assert size.sum(dim=1).eq(11).all()


def test_merging_exact_duplicates_changes_no_answer() -> None:
    """With proportional attention, two equal tokens merged into one (of size 2) are attended to as
    the pair was: after a merging block, the next block gives CLS the unmerged model's answer."""
    torch.manual_seed(5)
    first, second = Block(16, 2, 2.0, 0.0).eval(), Block(16, 2, 2.0, 0.0).eval()
    m = 4
    x = torch.randn(1, 1 + 2 * m, 16)
    x[:, 2::2] = x[:, 1:-1:2]  # set A's token 2k is set B's token 2k-1
    with torch.no_grad():
        full = second(first(x))
        merged, size = first.forward_merging(x, torch.ones(1, 1 + 2 * m, 1), r=m)
        after, _ = second.forward_merging(merged, size, r=1)
    assert merged.shape[1] == 1 + m
    assert size[0, 1:, 0].eq(2).all()
    torch.testing.assert_close(after[:, 0], full[:, 0], atol=1e-5, rtol=1e-4)


def test_merging_takes_r_tokens_from_each_block_and_is_checked() -> None:
    cfg = minimal(tactile_keep=49, merge_tokens=32)
    assert cfg.tokens_per_block == [246, 214, 182]
    assert cfg.flops_per_pair() < minimal(tactile_keep=49).flops_per_pair()
    with pytest.raises(ValueError, match="choose one"):
        tiny(merge_tokens=2, attentive_keep=4, attentive_from=1)
    with pytest.raises(ValueError, match="at most"):
        tiny(merge_tokens=tiny().max_merge_tokens() + 1)


@pytest.mark.parametrize(
    "pruning",
    [
        {"tactile_keep": 6, "attentive_keep": 8, "attentive_from": 1},
        {"tactile_keep": 6, "attentive_keep": 8, "attentive_from": 1, "attentive_fuse": True},
        {"tactile_keep": 6, "merge_tokens": 5},
    ],
    ids=["tactile+attentive", "tactile+attentive+fused", "tactile+merging"],
)
def test_a_pruned_model_exports_with_static_shapes_and_matches_torch(tmp_path: Path, pruning: dict) -> None:
    """TopK with a constant K: ONNX Runtime runs batches of any size and agrees with torch."""
    from model_export.export import export_bundle
    from model_export.training.inputs import specs_for

    torch.manual_seed(2)
    model = ViTaPEs(tiny(**pruning))
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    specs = specs_for(model.cfg)
    model.set_tactile_normalisation(specs[1].mean, specs[1].std)
    meta = {
        "labels": {"category": [f"c{i}" for i in range(20)], "hardness": ["hard", "soft"], "texture": ["s", "r"]},
        "inputs": {"visual": specs[0].__dict__, "tactile": specs[1].__dict__},
        "data": "random",
    }
    export_bundle(model, meta, tmp_path / "b", name="tiny-pruned", version="0.0.1")
    session = ort.InferenceSession(str(tmp_path / "b" / "model.onnx"), providers=["CPUExecutionProvider"])
    assert "TopK" in {n.op_type for n in onnx.load(str(tmp_path / "b" / "model.onnx")).graph.node}
    for batch in (1, 5):
        v, t = torch.randn(batch, 3, 32, 32), torch.randn(batch, 3, 32, 32)
        with torch.no_grad():
            want = model.eval()(v, t)["embedding"].numpy()
        got = session.run(["embedding"], {"visual": v.numpy(), "tactile": t.numpy()})[0]
        np.testing.assert_allclose(got, want, atol=1e-4)


def test_distillation_loss_is_zero_against_itself_and_grows_apart() -> None:
    logits = {"category": torch.randn(4, 20), "hardness": torch.randn(4, 2)}
    same = distillation_loss(logits, logits, ["category", "hardness"], temperature=2.0)
    assert abs(float(same)) < 1e-6
    other = {k: v + torch.randn_like(v) for k, v in logits.items()}
    assert float(distillation_loss(logits, other, ["category", "hardness"], temperature=2.0)) > 1e-3


def test_embedding_distillation_pulls_the_student_towards_its_teachers_directions() -> None:
    emb = torch.randn(4, 16)
    assert abs(float(embedding_loss(emb, 3 * emb))) < 1e-6  # the directions, not the lengths
    assert abs(float(embedding_loss(emb, -emb)) - 2.0) < 1e-6
    with pytest.raises(ValueError, match="teacher's width"):
        embedding_loss(emb, torch.randn(4, 8))
    # in the loss: the same student and teacher but a weight on the embeddings -> a larger loss
    torch.manual_seed(0)
    student, other = ViTaPEs(tiny()).eval(), ViTaPEs(tiny()).eval()
    v, t = torch.randn(2, 3, 32, 32), torch.randn(2, 3, 32, 32)
    y = {name: torch.zeros(2, dtype=torch.long) for name in student.heads}
    shift, scale = torch.zeros(1, 3, 1, 1), torch.ones(1, 3, 1, 1)
    plain, _ = supervised_loss(student, v, t, y, Teacher(other, shift, scale, 0.5, 2.0))
    with_emb, _ = supervised_loss(student, v, t, y, Teacher(other, shift, scale, 0.5, 2.0, embedding_weight=1.0))
    gap = float(with_emb - plain)
    with torch.no_grad():
        want = float(embedding_loss(student(v, t)["embedding"], other(v, t)["embedding"]))
    assert gap > 0
    assert gap == pytest.approx(want, rel=1e-4)
