"""`python -m model_export VERB [--config FILE] [--print-config] [flags]`: see each verb's --help.

Every verb's options are one typed config (model_export/cli/): its flags are generated from the
config's fields, `--config run.yaml` gives the same keys from a file (flags win), and
`--print-config` prints the resolved config as YAML without running anything.
"""

from __future__ import annotations

import argparse
import logging
import sys

from model_export.cli.typed import PROG, CliConfigError, add_verb, run_verb
from model_export.cli.verbs import VERBS
from model_export.config import ConfigError
from model_export.data.pairs import DataError


def parser() -> argparse.ArgumentParser:
    root = argparse.ArgumentParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = root.add_subparsers(dest="verb_name", required=True, metavar="VERB")
    for verb in VERBS:
        add_verb(sub, verb)
    return root


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    root = parser()
    args = root.parse_args(argv)
    try:
        return run_verb(args)
    except (CliConfigError, ConfigError, DataError) as exc:  # a wrong key or type, a model it cannot build, no data
        root.exit(2, f"{PROG} {args.verb_name}: {exc}\n")


if __name__ == "__main__":
    sys.exit(main())
