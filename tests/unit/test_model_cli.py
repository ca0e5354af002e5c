"""`python -m model_export`: every verb's flags generated from its typed config, `--config FILE`
(YAML or JSON, the flags' names with underscores; flags win), `--print-config`, and the refusals
that exit 2 naming the key. No torch: the command line is parsed and printed, nothing trains."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from model_export.__main__ import main
from model_export.cli.typed import flags, read_config_file
from model_export.cli.verbs import VERBS
from model_export.training.options import TrainConfig


def printed(capsys: pytest.CaptureFixture[str], *argv: str) -> dict[str, object]:
    assert main([*argv, "--print-config"]) == 0
    return yaml.safe_load(capsys.readouterr().out)  # type: ignore[no-any-return]


def refused(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    with pytest.raises(SystemExit) as exit_:
        main(list(argv))
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err


def test_print_config_gives_the_resolved_config_as_yaml(capsys: pytest.CaptureFixture[str]) -> None:
    config = printed(capsys, "train", "--data", "d", "--out", "o", "--steps", "5", "--no-bf16", "--init-blocks", "0,2")
    assert config["steps"] == 5
    assert config["bf16"] is False
    assert config["init_blocks"] == [0, 2]
    assert config["batch_size"] == TrainConfig.model_fields["batch_size"].default
    assert TrainConfig.model_validate(config) == TrainConfig(data="d", out="o", steps=5, bf16=False, init_blocks=[0, 2])


@pytest.mark.parametrize("suffix", [".yaml", ".json"])
def test_a_config_file_gives_the_keys_and_flags_win(
    tmp_path: Path, suffix: str, capsys: pytest.CaptureFixture[str]
) -> None:
    run = {"data": "d", "out": "o", "steps": 7, "batch_size": 4, "tactile_keep": 49, "tied_geometry": "auto"}
    path = tmp_path / f"run{suffix}"
    path.write_text(json.dumps(run) if suffix == ".json" else yaml.safe_dump(run))
    config = printed(capsys, "train", "--config", str(path), "--steps", "3")
    assert config["steps"] == 3  # the flag
    assert config["batch_size"] == 4  # the file
    assert config["tactile_keep"] == 49
    assert config["tied_geometry"] is None  # "auto": the data decides


def test_the_old_spellings_of_train_flags_still_read(capsys: pytest.CaptureFixture[str]) -> None:
    config = printed(capsys, "train", "--data", "d", "--out", "o", "--mode", "linear-probe", "--tied-geometry", "yes")
    assert config["mode"] == "linear_probe"
    assert config["tied_geometry"] is True
    assert printed(capsys, "synth", "--out", "s", "--n", "12")["n"] == 12  # a one-letter field keeps --n
    # docker/container_test.sh's one pair, all of it in train.txt
    assert printed(capsys, "synth", "--out", "s", "--n", "1", "--test-fraction", "0")["test_fraction"] == 0


def test_a_wrong_key_in_a_config_file_exits_2_naming_it(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "run.yaml"
    path.write_text("data: d\nout: o\nstpes: 3\n")
    err = refused(capsys, "train", "--config", str(path))
    assert f"{path}: stpes: unknown option" in err


def test_a_wrong_type_exits_2_naming_the_key_and_where_it_came_from(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "run.yaml"
    path.write_text("data: d\nout: o\nsteps: many\n")
    err = refused(capsys, "train", "--config", str(path), "--lr", "fast")
    assert f"{path}: steps: Input should be a valid integer" in err
    assert "--lr: Input should be a valid number" in err


@pytest.mark.parametrize(
    ("text", "says"),
    [("- a\n- b\n", "must hold a mapping"), ("data: [\n", "not valid YAML"), (None, "No such file")],
)
def test_a_config_file_that_is_not_one_exits_2(
    tmp_path: Path, text: str | None, says: str, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "run.yaml"
    if text is not None:
        path.write_text(text)
    assert says in refused(capsys, "train", "--config", str(path), "--data", "d", "--out", "o")


def test_a_missing_required_option_and_a_rule_between_fields_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert "--data is required" in refused(capsys, "train", "--out", "o")
    assert "--twins-only and --located-touch are options of --task material" in refused(
        capsys, "synth", "--out", "s", "--n", "4", "--task", "grasp", "--twins-only"
    )


def test_every_verb_reads_back_its_printed_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """For each verb, the YAML `--print-config` writes is a `--config` file giving the same config."""
    required = {"data": "d", "out": "o", "bundle": "b", "checkpoint": "c", "n": 4, "sensor": "gelsight"}
    for verb in VERBS:
        needed = {k: v for k, v in required.items() if k in verb.config.model_fields}
        needed.update({k: "x" for k, f in verb.config.model_fields.items() if f.is_required() and k not in needed})
        first = verb.config.model_validate(needed)
        path = tmp_path / f"{verb.name}.yaml"
        path.write_text(yaml.safe_dump(first.model_dump(mode="json", by_alias=True)))
        assert printed(capsys, verb.name, "--config", str(path)) == first.model_dump(mode="json", by_alias=True)


def test_flags_rebuild_the_config_they_were_taken_from(capsys: pytest.CaptureFixture[str]) -> None:
    config = TrainConfig(data="d", out="o", steps=9, bf16=False, init_blocks=[0, 2, 4], teacher="t.safetensors")
    assert TrainConfig.model_validate(printed(capsys, "train", *flags(config))) == config


def test_dashes_in_a_config_files_keys_read_as_underscores(tmp_path: Path) -> None:
    path = tmp_path / "run.yaml"
    path.write_text("batch-size: 4\n")
    assert read_config_file(path) == {"batch_size": 4}
