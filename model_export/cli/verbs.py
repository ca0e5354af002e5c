"""Every verb of `python -m model_export`, in the order `--help` lists them."""

from __future__ import annotations

from model_export.cli import bundle_verbs, data_verbs, train_verbs
from model_export.cli.typed import Verb

VERBS: tuple[Verb, ...] = (*data_verbs.VERBS, *train_verbs.VERBS, *bundle_verbs.VERBS)


def verb_named(name: str) -> Verb:
    for verb in VERBS:
        if verb.name == name:
            return verb
    raise KeyError(f"no verb {name!r}; the verbs: {', '.join(v.name for v in VERBS)}")
