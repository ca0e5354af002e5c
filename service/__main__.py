"""`python -m service`: serve with settings from the VITAPES_* environment."""

from __future__ import annotations

import sys

from pydantic import ValidationError

from service.settings import Settings


def main() -> int:
    try:
        settings = Settings()
    except ValidationError as exc:
        sys.stderr.write(f"invalid VITAPES_* settings:\n{exc}\n")
        return 2
    from service.server import serve

    return serve(settings)


if __name__ == "__main__":
    sys.exit(main())
