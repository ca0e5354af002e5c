"""Fine-tuning from a bundle and the sensor augmentation used to make the default model transfer."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from model_export.ablate import ARMS, Recipe, arm_config, curves_table, init_energy, row_values, table, training_curves
from model_export.from_onnx import checkpoint_from_bundle, load_bundle_model, parity_with_onnx
from model_export.training.augment import sensor_augment
from model_export.training.checkpoints import load_checkpoint
from model_export.training.inputs import TACTILE_SPEC, background_estimate
from model_export.training.options import TrainConfig
from vitapes_bundle.preprocess import InputSpec, normalise_batch

pytestmark = pytest.mark.torch  # imports torch (the model, the exporter)


@pytest.fixture(scope="module")
def trained_like_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny bundle whose every parameter is distinct, as after training (a fresh model's zero
    biases are deduplicated by the exporter and cannot name their weights)."""
    from model_export.config import tiny
    from model_export.export import export_bundle
    from model_export.model import ViTaPEs
    from model_export.training.inputs import specs_for

    torch.manual_seed(0)
    model = ViTaPEs(tiny())
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    specs = specs_for(model.cfg)
    meta = {
        "labels": {
            "category": [f"class{i}" for i in range(20)],
            "hardness": ["hard", "soft"],
            "texture": ["smooth", "rough"],
        },
        "inputs": {"visual": specs[0].__dict__, "tactile": specs[1].__dict__},
        "data": "random",
    }
    out = tmp_path_factory.mktemp("bundles") / "tiny-trained"
    export_bundle(model, meta, out, name="tiny-trained", version="0.0.2")
    return out


def test_a_bundle_loads_back_into_torch_within_1e_4(trained_like_bundle: Path, tmp_path: Path) -> None:
    model, manifest = load_bundle_model(trained_like_bundle)
    assert parity_with_onnx(model, trained_like_bundle / "model.onnx") <= 1e-4
    report = checkpoint_from_bundle(trained_like_bundle, tmp_path / "init")
    reloaded, meta = load_checkpoint(Path(report["checkpoint"]))
    assert meta["source"]["version"] == manifest["version"]
    for key, value in model.state_dict().items():
        torch.testing.assert_close(reloaded.state_dict()[key], value, rtol=0, atol=0)


def test_the_shipped_bundle_loads_back_into_torch(shipped_bundle: Path) -> None:
    model, _ = load_bundle_model(shipped_bundle)
    assert parity_with_onnx(model, shipped_bundle / "model.onnx", batch=2) <= 1e-4


def _frames(n: int, size: int = 32) -> np.ndarray:
    """A fixed background with a bright blob at a different place in each frame."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:size, 0:size]
    background = np.stack([yy * 3 + 60, xx * 2 + 90, np.full_like(xx, 120)], -1).astype(np.float32)
    frames = []
    for _ in range(n):
        cy, cx = rng.uniform(4, size - 4, 2)
        blob = 80 * np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / 8.0)
        frames.append(np.clip(background + blob[..., None], 0, 255))
    return np.stack(frames).astype(np.uint8)


def test_background_estimate_recovers_the_no_contact_frame() -> None:
    spec = InputSpec((32, 32), TACTILE_SPEC.mean, TACTILE_SPEC.std)
    frames = _frames(64)
    estimate = background_estimate(frames, spec)
    truth = normalise_batch(_frames(1)[:1] * 0 + frames.min(0, keepdims=True), spec)
    assert estimate.shape == (1, 3, 32, 32)
    assert float((estimate - torch.from_numpy(truth)).abs().max()) < 0.2  # within ~2 grey levels


def test_sensor_augment_changes_the_look_but_keeps_shape_and_range() -> None:
    spec = InputSpec((32, 32), TACTILE_SPEC.mean, TACTILE_SPEC.std)
    frames = _frames(16)
    t = torch.from_numpy(normalise_batch(frames, spec))
    bg = background_estimate(frames, spec)
    gen = torch.Generator().manual_seed(0)
    out = sensor_augment(t, bg, spec, gen, p=1.0)
    assert out.shape == t.shape
    assert torch.isfinite(out).all()
    mean = torch.tensor(spec.mean).reshape(1, 3, 1, 1)
    std = torch.tensor(spec.std).reshape(1, 3, 1, 1)
    rgb = out * std + mean
    assert float(rgb.min()) >= -1e-5
    assert float(rgb.max()) <= 1 + 1e-5
    assert float((out - t).abs().mean()) > 0.1  # a visible change of look
    untouched = sensor_augment(t, bg, spec, torch.Generator().manual_seed(0), p=0.0)
    torch.testing.assert_close(untouched, t)


def test_ablation_table_lists_every_arm_and_what_is_missing() -> None:
    recipe = Recipe(data="d", eval_data="e", cross_data="c", out="o")
    row = {
        "category_top1": 0.9,
        "hardness_top1": 0.95,
        "texture_top1": 0.97,
        "zero_shot_top1_same_sensor": 0.8,
        "zero_shot_top1_cross_sensor": 0.6,
        "mask_0.4": 0.85,
        "mask_1.0": 0.5,
    }
    text = table(recipe, {(ARMS[0].name, 0): row, (ARMS[0].name, 1): {**row, "category_top1": 0.8}})
    assert "| both learned (reference) | 2/2 | 85.0 (80.0-90.0) | - | - |" in text  # no twin split in row
    assert text.count("not run") == 9 * (len(ARMS) - 1)
    assert len({recipe.slug(a) for a in ARMS}) == len(ARMS)
    verb, train = recipe.plan(ARMS[5], 1)[0]
    assert verb == "train"
    assert isinstance(train, TrainConfig)
    assert train.seed == 1
    assert train.init is None
    assert train.threads == 2
    assert train.stem == "pe_after"  # the arm's
    located = row_values(
        {
            "category_top1": 0.7,
            "category_top1_by_feel": {"twins": 0.5, "others": 0.83},
            "tactile_masking_category_top1": {"0.4": 0.6, "1.0": 0.2},
        }
    )
    assert "| both learned (reference) | 1/2 | 70.0 | 50.0 | 83.0 |" in table(recipe, {(ARMS[0].name, 0): located})


def test_a_two_stage_curriculum_trains_the_first_stage_unaugmented_then_starts_from_it() -> None:
    recipe = Recipe(data="d", eval_data="e", cross_data="c", out="o", first_stage_data="left", first_stage_steps=300)
    (_, first), (_, second), (verb, _), _ = recipe.plan(ARMS[3], 0)
    assert isinstance(first, TrainConfig)
    assert isinstance(second, TrainConfig)
    assert first.data == Path("left")
    assert first.out == Path("o/neither-s0/stage1")
    assert first.steps == 300
    assert first.augment == 0
    assert first.local_pe == second.local_pe == "none"  # the arm's
    assert second.init == Path("o/neither-s0/stage1/final.safetensors")
    assert second.init_heads
    assert second.augment == 1.0
    assert second.data == Path("d")
    assert verb == "export"


def test_ablate_runs_each_step_as_a_command_over_its_written_config(tmp_path: Path) -> None:
    """The commands ablate runs and logs are `--config FILE` lines whose files read back as the plan."""
    from model_export.cli.typed import read_config_file

    recipe = Recipe(data="d", eval_data="e", cross_data="c", out=str(tmp_path))
    plan = recipe.plan(ARMS[1], 0)
    commands = recipe.commands(ARMS[1], 0)
    assert [c[3] for c in commands] == [verb for verb, _ in plan]
    for (_, config), argv in zip(plan, commands, strict=True):
        assert argv[4] == "--config"
        assert type(config).model_validate(read_config_file(Path(argv[5]))) == config


def test_ablate_refuses_a_first_stage_without_its_steps() -> None:
    with pytest.raises(ValueError, match="go together"):
        Recipe(first_stage_data="left")


def train_log_line(step: int, acc: float) -> str:
    """One of the progress lines `train` logs every 20 steps."""
    return f"2026-12-18 11:24:46,422 INFO model_export.training.loop: step {step} loss 0.1 acc {acc:.3f} lr 1e-04\n"


def test_training_curves_split_a_curriculum_log_into_its_stages() -> None:
    stage1 = "".join(train_log_line(20 * i, 0.5 if i < 5 else 1.0) for i in range(1, 21))
    stage2 = "".join(train_log_line(20 * i, 0.5) for i in range(1, 31))
    (first, second) = training_curves("supervised: 5%|\r" + stage1 + "export ...\n" + stage2, window=4)
    assert first == (400, 1.0, 160)  # the 4-step mean first reaches 90% at the 8th logged step
    assert second == (600, 0.5, None)


def test_curves_table_reports_each_run_with_its_test_figures(tmp_path: Path) -> None:
    run = tmp_path / "neither-s0"
    run.mkdir()
    (run / "log.txt").write_text(
        "".join(train_log_line(20 * i, 0.875) for i in range(1, 41))
        + "".join(train_log_line(20 * i, 1.0) for i in range(1, 301))
    )
    (run / "eval.json").write_text(
        json.dumps(
            {
                "category_top1": 0.9,
                "category_top1_by_feel": {"twins": 0.998},
                "tactile_masking_category_top1": {"1.0": 0.477},
            }
        )
    )
    assert "| neither-s0 | 87.5 | 200 (of 6000) | 100.0 | 99.8 | 47.7 |" in curves_table(tmp_path)


def test_init_energy_shows_fixed_tables_swamping_the_tokens() -> None:
    assert arm_config(ARMS[-1]) == {"local_pe": "sinusoidal", "global_pe": "sinusoidal", "sinusoid_scale": 0.028}
    rows = {
        line.split(" | ")[0].strip("| "): line.split(" | ")[1:]
        for line in init_energy(
            Recipe(data="d", eval_data="e", cross_data="c", out="o", preset="tiny", img_size=32)
        ).splitlines()[2:]
    }
    assert set(rows) == {a.name for a in ARMS}
    share = {name: float(cells[1].strip(" |")) for name, cells in rows.items()}
    assert share["sinusoidal local and global"] < 0.1 < share["both learned (reference)"]  # amplitude-1 tables
    assert share["sinusoidal scaled (x0.028)"] > 0.1


def test_a_shallower_model_starts_from_the_blocks_it_names() -> None:
    from model_export.config import tiny
    from model_export.model import ViTaPEs
    from model_export.training.checkpoints import transfer_encoder

    torch.manual_seed(0)
    deep = ViTaPEs(tiny(depth=4))
    shallow = ViTaPEs(tiny(depth=2))
    transfer_encoder(shallow, deep, heads=True, blocks=[1, 3])
    for new, old in ((0, 1), (1, 3)):
        assert torch.equal(shallow.blocks[new].attn.q.weight, deep.blocks[old].attn.q.weight)
        assert torch.equal(shallow.blocks[new].mlp[3].bias, deep.blocks[old].mlp[3].bias)
    assert torch.equal(shallow.norm.weight, deep.norm.weight)
    transfer_encoder(shallow, deep)  # by default the first blocks
    assert torch.equal(shallow.blocks[1].attn.v.weight, deep.blocks[1].attn.v.weight)
    with pytest.raises(ValueError, match="must name 2 of the --init encoder's blocks 0-3"):
        transfer_encoder(shallow, deep, blocks=[0, 4])
