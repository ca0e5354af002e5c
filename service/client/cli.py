"""`python -m service.client kserve-body VISUAL TACTILE [--url URL]`: a KServe v2 infer body;
`python -m service.client embed-dataset DATA --out FILE.parquet [--url URL]`: a data set embedded."""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
from collections.abc import Callable
from typing import Any

import httpx

import service.client.embed_dataset as embedding
from service.client.async_client import AsyncVitapesClient
from service.client.kserve import kserve_body
from service.client.sync_client import VitapesClient
from service.client.values import DEFAULT_URL, Image, Pair, VitapesError


def _cli_sensor_frames(
    client: VitapesClient, info: dict[str, Any], sensor: str | None, frame: str | None
) -> dict[str, Image] | None:
    """The no-contact frame a model fed difference frames needs: the file given, else the server's."""
    reference = info.get("preprocess", {}).get("tactile_reference")
    if not reference:
        return None
    name = sensor or reference["trained_on"]
    return {name: frame if frame else client.sensor_frame(name)}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m service.client", description=main.__doc__)
    sub = p.add_subparsers(dest="verb", required=True)
    k = sub.add_parser("kserve-body", help="a KServe v2 infer request of one pair, preprocessed as /model says")
    k.add_argument("visual")
    k.add_argument("tactile")
    k.add_argument("--tactile-b", default=None, help="the second tactile image of a 6-channel bundle")
    k.add_argument("--url", default=DEFAULT_URL, help="the server whose /model gives the preprocessing")
    k.add_argument("--sensor", help="the tactile sensor's name, for a model fed difference frames")
    k.add_argument(
        "--sensor-frame",
        metavar="IMAGE",
        help="that sensor's no-contact frame (default: the server's, GET /model/sensors/NAME)",
    )
    _add_embed_dataset(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    """`python -m service.client kserve-body VISUAL TACTILE [--url URL]`: print a KServe v2 infer body;
    `embed-dataset DATA --out FILE.parquet`: embed a data set through the service."""
    args = _parser().parse_args(argv)
    if args.verb == "embed-dataset":
        return _embed_dataset(args)
    with VitapesClient(args.url) as client:
        info = client.model()
        frames = _cli_sensor_frames(client, info, args.sensor, args.sensor_frame)
    json.dump(kserve_body(info, [Pair(args.visual, args.tactile, args.tactile_b, args.sensor)], frames), sys.stdout)
    sys.stdout.write("\n")
    return 0


# -- embed-dataset (service.client.embed_dataset) ----------------------------------------------------
def _count(low: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        if not text.isdigit() or int(text) < low:
            raise argparse.ArgumentTypeError(f"want a whole number >= {low}, got {text!r}")
        return int(text)

    return parse


def _add_embed_dataset(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """The `embed-dataset` verb, described by its module's docstring."""
    e = sub.add_parser(
        "embed-dataset",
        help="embed every pair of a data set through the service into a Parquet file (resumable)",
        description=embedding.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    e.add_argument("data", help="the data set's folder (Touch-and-Go layout)")
    e.add_argument("--url", default=DEFAULT_URL, help="the server")
    e.add_argument("--out", required=True, metavar="FILE.parquet", help="the Parquet file, created or completed")
    e.add_argument(
        "--limit", type=_count(0), metavar="N", help="embed at most N more pairs in this run (a later run goes on)"
    )
    e.add_argument("--register", action="store_true", help="put the rows in the gallery (id, category name)")
    e.add_argument(
        "--concurrency", type=_count(1), metavar="N", help="requests in flight (default: 2 per engine worker)"
    )
    e.add_argument("--pairs-per-request", type=_count(1), metavar="N", help="default: the server's max batch size")
    e.add_argument("--sensor", help="the pairs' tactile sensor (default: the data set's synth.json)")
    e.add_argument("--model", help="the model to compute with (default: the server's default model)")
    e.add_argument("--api-key", default=os.environ.get("VITAPES_API_KEY"), help="default: $VITAPES_API_KEY")
    e.add_argument("--timeout", type=float, default=120.0, help="seconds one request may take")
    e.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def _embed_dataset(args: argparse.Namespace) -> int:
    """embed-dataset: 0 done, 1 the server failed or cannot be reached, 2 DATA or FILE will not do, 130 interrupted."""

    async def run() -> embedding.EmbedSummary:
        settings = {"api_key": args.api_key, "model": args.model, "timeout_s": args.timeout}
        async with AsyncVitapesClient(url=args.url, **settings) as client:
            return await embedding.embed_dataset(
                client,
                args.data,
                args.out,
                limit=args.limit,
                register=args.register,
                concurrency=args.concurrency,
                pairs_per_request=args.pairs_per_request,
                sensor=args.sensor,
                progress=not args.no_progress,
            )

    try:
        summary = asyncio.run(run())
    except (embedding.LayoutError, embedding.EmbedDatasetError) as exc:
        return _fail(str(exc), 2)
    except VitapesError as exc:
        return _fail(f"the server answered {exc}", 1)
    except httpx.TransportError as exc:
        return _fail(f"cannot reach {args.url}: {exc!r}", 1)
    except KeyboardInterrupt:
        return _fail(f"interrupted; the rows so far are kept beside {args.out}: the same command goes on", 130)
    sys.stdout.write(summary.line() + "\n")
    return 0


def _fail(message: str, code: int) -> int:
    sys.stderr.write(f"embed-dataset: {message}\n")
    return code
