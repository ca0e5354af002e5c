# `.venv/bin/pre-commit install` once in a clone (make setup installs pre-commit): then every commit runs these.
# Local hooks on the project's own .venv (make setup), so they need no download and run the same
# ruff version as `make lint`.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: .venv/bin/ruff check --fix
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format
        entry: .venv/bin/ruff format
        language: system
        types: [python]
      - id: no-large-files
        name: no file over 1 MiB (the shipped bundles under models/ excepted)
        entry: bash -c 'status=0; for f in "$@"; do [ "$(stat -c %s "$f")" -le 1048576 ] || { echo "$f is over 1 MiB"; status=1; }; done; exit $status' --
        language: system
        exclude: ^models/
