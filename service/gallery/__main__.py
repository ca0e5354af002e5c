"""`python -m service.gallery migrate|schema`: move a file gallery into PostgreSQL, create the schema.

Defaults come from the service's own settings (VITAPES_MODEL_DIR, VITAPES_DATA_DIR,
VITAPES_GALLERY_URL), so the same environment that runs the service runs the migration.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from service.gallery.file_store import FileStore, read_npz
from service.gallery.postgres import PostgresStore, connect
from service.gallery.schema import ensure_schema
from service.settings import Settings
from vitapes_bundle.bundle import load_bundle

logger = logging.getLogger(__name__)


def _parser(settings: Settings) -> argparse.ArgumentParser:
    url = settings.gallery_url.get_secret_value() if settings.gallery_url else None
    p = argparse.ArgumentParser(prog="python -m service.gallery", description=__doc__)
    p.add_argument("--url", default=url, help="postgresql://... (default: VITAPES_GALLERY_URL)")
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("schema", help="create or upgrade the schema (idempotent) and print its version")
    m = sub.add_parser("migrate", help="copy a model's file gallery into PostgreSQL; ids already there are kept")
    m.add_argument("--model-dir", type=Path, default=settings.model_dir, help="bundle: names the gallery")
    m.add_argument("--data-dir", type=Path, default=settings.data_dir, help="where the file gallery lives")
    return p


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    args = _parser(Settings()).parse_args(argv)
    if not args.url:
        logger.error("no database: pass --url or set VITAPES_GALLERY_URL")
        return 2
    result: dict[str, object]
    if args.command == "schema":
        with connect(args.url) as conn:
            result = {"schema_version": ensure_schema(conn)}
    else:
        result = migrate(args.url, args.model_dir, args.data_dir)
    sys.stdout.write(json.dumps(result) + "\n")
    return 0


def migrate(url: str, model_dir: Path, data_dir: Path) -> dict[str, object]:
    """Copy `<data_dir>/<model name>/references.npz` into the model's PostgreSQL gallery."""
    bundle = load_bundle(model_dir)
    dim = int(bundle.references.embeddings.shape[1])
    path = FileStore(data_dir, bundle.name, dim).path
    refs = read_npz(path, dim)
    store = PostgresStore(url, bundle.name, bundle.manifest.version, dim)
    try:
        added = store.import_missing(refs)
    finally:
        store.close()
    return {
        "model": bundle.name,
        "version": bundle.manifest.version,
        "file": str(path),
        "in_file": len(refs.ids),
        "added": added,
        "already_there": len(refs.ids) - added,
    }


if __name__ == "__main__":
    sys.exit(main())
