"""pyproject.toml's filterwarnings: a DeprecationWarning that the project's own code issues fails the
test that triggers it, one that a third-party library issues does not (an `ignore` entry earlier in the
list would otherwise hide ours too)."""

from __future__ import annotations

import warnings

import pytest


def test_a_deprecation_warning_from_the_project_is_an_error() -> None:
    assert __name__.startswith("tests.")  # the module the filter's regex sees
    with pytest.raises(DeprecationWarning, match="ours"):
        warnings.warn("ours", DeprecationWarning, stacklevel=1)


def test_a_deprecation_warning_from_a_third_party_module_is_ignored() -> None:
    with warnings.catch_warnings(record=True) as seen:
        # catch_warnings keeps the filters pytest set; `record` only collects what they let through.
        warnings.warn_explicit("theirs", DeprecationWarning, "thirdparty.py", 1, module="somethirdparty")
    assert seen == []
