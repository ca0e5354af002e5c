"""A verb's command line generated from its typed config, with `--config FILE` and `--print-config`.

Each verb of `python -m model_export` is a pydantic model (its options, typed and described once)
and a function that runs it. pydantic-settings' `CliSettingsSource` writes the argparse flags from
the model's fields (kebab-case, `--x/--no-x` for booleans, lists as `a,b` or repeated flags), so
a new option is one field. The values are resolved in this order, later winning: the fields'
defaults, the keys of `--config` (YAML or JSON; the flags' names with underscores), the flags.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import typing
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ValidationError
from pydantic_settings import CliSettingsSource

PROG = "python -m model_export"


class CliConfigError(ValueError):
    """A config file or flag that does not make a valid config: the command line exits 2 with it."""


@dataclass(frozen=True)
class Verb:
    name: str
    help: str
    config: type[BaseModel]
    run: Callable[[Any], int]  # the resolved config -> the exit status


def add_verb(sub: argparse._SubParsersAction, verb: Verb) -> None:  # type: ignore[type-arg]
    parser = sub.add_parser(verb.name, help=verb.help, description=verb.help)
    parser.add_argument(
        "--config",
        metavar="FILE",
        dest="config_file",
        help="YAML or JSON file whose keys are this verb's flags with underscores (e.g. batch_size: 16); "
        "flags given here win over it",
    )
    parser.add_argument(
        "--print-config", action="store_true", help="print the resolved config as YAML and exit (nothing runs)"
    )
    source = CliSettingsSource(
        verb.config,
        root_parser=parser,
        cli_kebab_case=True,
        cli_implicit_flags=True,
        cli_parse_none_str="null",
        cli_avoid_json=True,
    )
    add_old_spellings(parser, verb.config)
    parser.set_defaults(verb=verb, flag_source=source)


def add_old_spellings(parser: argparse.ArgumentParser, model: type[BaseModel]) -> None:
    """The flags the verbs took before they were generated, where pydantic-settings spells them
    otherwise: `--n` for a one-letter field (it writes `-n`), and `--no-x` for an optional switch
    (it writes `--x true|false|null`)."""
    for name, field in model.model_fields.items():
        if len(name) == 1:
            parser.add_argument(f"--{name}", dest=name, default=argparse.SUPPRESS, help=argparse.SUPPRESS)
        if set(typing.get_args(field.annotation)) == {bool, type(None)}:
            flag = f"--no-{name.replace('_', '-')}"
            parser.add_argument(
                flag, dest=name, action="store_const", const="false", default=argparse.SUPPRESS, help=f"{name}: false"
            )


def run_verb(args: argparse.Namespace) -> int:
    verb: Verb = args.verb
    config = resolve(verb.config, args.flag_source, args)
    if args.print_config:
        sys.stdout.write(to_yaml(config))
        return 0
    return verb.run(config)


def resolve(model: type[BaseModel], source: CliSettingsSource[Any], args: argparse.Namespace) -> BaseModel:
    """Defaults, then the config file's keys, then the flags given: validated as `model`."""
    from_file = read_config_file(Path(args.config_file)) if args.config_file else {}
    flags = source(parsed_args=args)()
    try:
        return model.model_validate({**from_file, **flags})
    except ValidationError as exc:
        raise CliConfigError(describe(exc, flags, args.config_file)) from None


def read_config_file(path: Path) -> dict[str, Any]:
    """A YAML or JSON mapping of option names to values (dashes in a name read as underscores)."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise CliConfigError(f"--config {path}: {exc.strerror or exc}") from None
    try:
        data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        raise CliConfigError(
            f"--config {path}: not valid {'JSON' if path.suffix == '.json' else 'YAML'}: {exc}"
        ) from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise CliConfigError(f"--config {path}: the file must hold a mapping of option names to values")
    return {str(k).replace("-", "_"): v for k, v in data.items()}


def describe(exc: ValidationError, flags: dict[str, Any], config_file: str | None) -> str:
    """One line per wrong key, saying where it came from: `--steps: ...` or `run.yaml: steps: ...`."""
    lines = []
    for error in exc.errors():
        if not error["loc"]:  # a rule between fields (a model validator): its own sentence
            lines.append(str(error["msg"]).removeprefix("Value error, "))
            continue
        key = str(error["loc"][0])
        where = f"--{key.replace('_', '-')}" if key in flags else f"{config_file}: {key}" if config_file else key
        if error["type"] == "extra_forbidden":
            lines.append(f"{where}: unknown option (the keys are the flags' names with underscores; see --help)")
        elif error["type"] == "missing":
            lines.append(f"--{key.replace('_', '-')} is required (a flag, or the key {key} in --config)")
        else:
            lines.append(f"{where}: {error['msg']} (got {error['input']!r})")
    return "; ".join(lines)


def to_yaml(config: BaseModel) -> str:
    return yaml.safe_dump(config.model_dump(mode="json", by_alias=True), sort_keys=False)


def write_config(config: BaseModel, path: Path) -> Path:
    """`config` as a YAML file that `--config` reads back into the same values."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(to_yaml(config))
    return path


def command(verb: str, config: BaseModel, path: Path) -> list[str]:
    """The command line that runs `verb` with `config` (written to `path`): what ablate and the GPU
    session run and print, so a step is rerun by copying its line."""
    return [sys.executable, "-m", "model_export", verb, "--config", str(write_config(config, path))]


def run_command(argv: list[str], log: Path | None = None) -> None:
    """Run a verb's command as a subprocess (its output appended to `log`); raise if it fails."""
    if log is None:
        subprocess.run(argv, check=True)
        return
    with log.open("a") as out:
        subprocess.run(argv, check=True, stdout=out, stderr=subprocess.STDOUT)


def flags(config: BaseModel) -> list[str]:
    """The flags that give `config` its values, those set or differing from the defaults: the
    command line a record quotes (`python -m model_export VERB` + these)."""
    argv: list[str] = []
    for name, field in type(config).model_fields.items():
        value = getattr(config, name)
        default = None if field.is_required() else field.get_default(call_default_factory=True)
        if name not in config.model_fields_set and value == default:
            continue
        flag = "--" + (field.alias or name).replace("_", "-")
        if isinstance(value, bool):
            argv.append(flag if value else "--no-" + flag[2:])
        elif isinstance(value, list | tuple):
            argv += [flag, ",".join(str(v) for v in value)]
        else:
            argv += [flag, "null" if value is None else str(value)]
    return argv
