"""A training run as a user starts it: `python -m model_export train --config run.yaml`, alone or
under torchrun (DistributedDataParallel over gloo on the CPU), resumed, and what it writes beside
its checkpoints (the resolved config, provenance)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

pytestmark = pytest.mark.torch  # trains

# fp32, the augmentations and the sensor look on: 1 and 2 processes must take the same steps.
RUN = {
    "preset": "tiny",
    "img_size": 32,
    "batch_size": 8,
    "warmup_steps": 1,
    "lr": 1e-3,
    "bf16": False,
    "threads": 1,
    "sensor_aug": 0.5,
    "progress": False,
}


def train(config: Path, out: Path, processes: int, steps: int, *more: str) -> subprocess.CompletedProcess[str]:
    verb = ["-m", "model_export", "train", "--config", str(config), "--out", str(out), "--steps", str(steps), *more]
    launcher = ["-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={processes}"] if processes > 1 else []
    done = subprocess.run([sys.executable, *launcher, *verb], capture_output=True, text=True, timeout=600, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    return done


def weights(run: Path) -> dict[str, object]:
    from safetensors.torch import load_file

    return load_file(str(run / "final.safetensors"))


def max_difference(a: Path, b: Path) -> float:
    wa, wb = weights(a), weights(b)
    assert wa.keys() == wb.keys()
    return max(float((wa[k] - wb[k]).abs().max()) for k in wa)  # type: ignore[operator, union-attr]


@pytest.fixture(scope="module")
def run_config(tmp_path_factory: pytest.TempPathFactory, synth_dir: Path) -> Path:
    path = tmp_path_factory.mktemp("runs") / "run.yaml"
    path.write_text(yaml.safe_dump({**RUN, "data": str(synth_dir)}))
    return path


@pytest.mark.timeout(900)  # four short trainings and their process starts, on the slowest CPU
def test_two_processes_take_the_steps_one_process_takes_and_resume_alike(run_config: Path, tmp_path: Path) -> None:
    one, two = tmp_path / "one", tmp_path / "two"
    alone = train(run_config, one, 1, 3)
    together = train(run_config, two, 2, 3)
    assert max_difference(one, two) < 1e-4
    # One process answers and reports; each writes its checkpoint once.
    assert together.stdout.count('"checkpoint"') == alone.stdout.count('"checkpoint"') == 1
    assert together.stderr.count("data-parallel: 2 processes") == 1
    # Resumed to 5 steps from step 3's checkpoint, alike on 1 and 2 processes.
    train(run_config, one, 1, 5)
    resumed = train(run_config, two, 2, 5)
    assert "resuming from" in resumed.stderr
    assert json.loads((two / "final.json").read_text())["step"] == 5
    assert max_difference(one, two) < 1e-4


def test_a_global_batch_that_does_not_divide_is_refused(run_config: Path, tmp_path: Path) -> None:
    verb = ["-m", "model_export", "train", "--config", str(run_config), "--out", str(tmp_path), "--batch-size", "7"]
    launcher = ["-m", "torch.distributed.run", "--standalone", "--nproc-per-node=2"]
    done = subprocess.run([sys.executable, *launcher, *verb], capture_output=True, text=True, timeout=300, check=False)
    assert done.returncode != 0
    assert "batch_size 7 is the global batch: it must divide by the 2 processes" in done.stderr


def test_a_run_writes_its_config_and_provenance_beside_its_checkpoints(
    run_config: Path, synth_dir: Path, tmp_path: Path
) -> None:
    from model_export.training.options import TrainConfig

    run = tmp_path / "run"
    train(run_config, run, 1, 2, "--eval-data", str(synth_dir))
    resolved = TrainConfig.model_validate(yaml.safe_load((run / "config.yaml").read_text()))
    assert resolved.steps == 2
    assert resolved.out == run
    for checkpoint in ("last.json", "final.json"):
        provenance = json.loads((run / checkpoint).read_text())["provenance"]
        assert TrainConfig.model_validate(provenance["config"]) == resolved
        assert set(provenance["data_files"]) >= {"train.txt", "test.txt"}
        assert all(len(digest) == 64 for digest in provenance["data_files"].values())
        assert provenance["versions"]["torch"].startswith("2.13.0")
        assert {"onnx", "onnxruntime", "python"} <= provenance["versions"].keys()
        assert provenance["commit"] is None or len(provenance["commit"]) == 40
        assert list((run / "tensorboard").glob("events.out.tfevents.*"))  # the scalars
    evaluated = json.loads((run / "last.json").read_text())["eval"]  # top-1 at the save, per head
    assert set(evaluated) == {"category_top1", "hardness_top1", "texture_top1"}
    assert all(0.0 <= v <= 1.0 for v in evaluated.values())


def test_the_data_fingerprint_changes_with_the_split(tmp_path: Path) -> None:
    from model_export.training.provenance import data_fingerprint

    (tmp_path / "train.txt").write_text("a/1.jpg,0\n")
    (tmp_path / "image.jpg").write_bytes(b"not a split file")
    before = data_fingerprint(tmp_path)
    assert set(before) == {"train.txt"}
    (tmp_path / "train.txt").write_text("a/1.jpg,1\n")
    assert data_fingerprint(tmp_path)["train.txt"] != before["train.txt"]
