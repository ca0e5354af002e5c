"""`python -m service.client kserve-body VISUAL TACTILE [--url URL]`: a KServe v2 infer body;
`python -m service.client embed-dataset DATA --out FILE.parquet [--url URL]`: a data set embedded;
`python -m service.client predict-recording RECORDING --camera TOPIC --tactile TOPIC --out OUT`: a
ROS bag or MCAP file through the service (its modules, and rosbags, are imported by that verb only)."""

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
import service.client.recordings as recordings
from service.client import preparing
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
    _add_predict_recording(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    """`python -m service.client kserve-body VISUAL TACTILE [--url URL]`: print a KServe v2 infer body;
    `embed-dataset DATA --out FILE.parquet`: embed a data set through the service;
    `predict-recording RECORDING --camera TOPIC --tactile TOPIC --out OUT.parquet|OUT.mcap`: a recording."""
    parser = _parser()
    args = parser.parse_args(argv)
    if getattr(args, "prepare", None) and not preparing.available():
        parser.error("--prepare needs OpenCV and vitapes_bundle: install vitapes-serving, not vitapes-client")
    if args.verb == "embed-dataset":
        return _embed_dataset(args)
    if args.verb == "predict-recording":
        return _predict_recording(args)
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


def _add_load(parser: argparse.ArgumentParser) -> None:
    """The options embed-dataset and predict-recording share: the server, the load, the bar."""
    parser.add_argument(
        "--concurrency", type=_count(1), metavar="N", help="requests in flight (default: 2 per engine worker)"
    )
    parser.add_argument("--pairs-per-request", type=_count(1), metavar="N", help="default: the server's max batch size")
    parser.add_argument("--model", help="the model to compute with (default: the server's default model)")
    parser.add_argument("--api-key", default=os.environ.get("VITAPES_API_KEY"), help="default: $VITAPES_API_KEY")
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds one request may take")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    parser.add_argument(
        "--prepare",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="send the frames decoded and resized at the model's input size, as the server would make them "
        "(default: where OpenCV and vitapes_bundle are installed; docs/api.md, Frames prepared by the client)",
    )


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
    e.add_argument("--sensor", help="the pairs' tactile sensor (default: the data set's synth.json)")
    _add_load(e)


def _embed_dataset(args: argparse.Namespace) -> int:
    """embed-dataset: 0 done, 1 the server failed or cannot be reached, 2 DATA or FILE will not do, 130 interrupted."""

    async def run() -> embedding.EmbedSummary:
        settings = {"api_key": args.api_key, "model": args.model, "timeout_s": args.timeout, "prepare": args.prepare}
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


def _fail(message: str, code: int, verb: str = "embed-dataset") -> int:
    sys.stderr.write(f"{verb}: {message}\n")
    return code


# -- predict-recording (service.client.recordings) ---------------------------------------------------
def _milliseconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not value >= 0:  # also NaN
        raise argparse.ArgumentTypeError(f"want milliseconds >= 0, got {text!r}")
    return value


def _add_predict_recording(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """The `predict-recording` verb, described by its package's docstring."""
    r = sub.add_parser(
        "predict-recording",
        help="a ROS 1/2 bag or MCAP file through the service, one answer a tactile frame, into Parquet or MCAP",
        description=recordings.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    r.add_argument("recording", help="a ROS 1 .bag, a ROS 2 bag folder (SQLite or MCAP) or an .mcap file")
    r.add_argument("--url", default=DEFAULT_URL, help="the server")
    r.add_argument(
        "--camera", required=True, metavar="TOPIC", help="the camera's topic (sensor_msgs/Image or CompressedImage)"
    )
    r.add_argument("--tactile", required=True, metavar="TOPIC", help="the tactile sensor's topic: one answer a frame")
    r.add_argument(
        "--slop-ms", type=_milliseconds, default=50.0, metavar="MS", help="how far the camera frame may be (50)"
    )
    r.add_argument("--out", required=True, metavar="OUT.parquet|OUT.mcap", help="created, or completed")
    r.add_argument(
        "--limit", type=_count(0), metavar="N", help="at most N more pairs in this run (a later run goes on)"
    )
    r.add_argument("--with-inputs", action="store_true", help="copy the camera and tactile topics into OUT.mcap")
    r.add_argument("--sensor", help="the tactile sensor, for a model fed difference frames (default: its own)")
    _add_load(r)


def _predict_recording(args: argparse.Namespace) -> int:
    """predict-recording: 0 done, 1 the server failed or cannot be reached, 2 RECORDING, a topic or OUT
    will not do, 130 interrupted."""
    try:
        from service.client.recordings.run import predict_recording
    except ImportError as exc:  # rosbags, mcap, mcap-ros2-support, numpy or pyarrow
        return _fail(
            f"needs {(exc.name or 'a package').split('.')[0]}, of the recordings extra: "
            "pip install 'vitapes-client[recordings]'",
            2,
            "predict-recording",
        )

    async def run() -> str:
        settings = {"api_key": args.api_key, "model": args.model, "timeout_s": args.timeout, "prepare": args.prepare}
        async with AsyncVitapesClient(url=args.url, **settings) as client:
            summary = await predict_recording(
                client,
                args.recording,
                args.out,
                camera=args.camera,
                tactile=args.tactile,
                slop_ms=args.slop_ms,
                limit=args.limit,
                sensor=args.sensor,
                with_inputs=args.with_inputs,
                concurrency=args.concurrency,
                pairs_per_request=args.pairs_per_request,
                progress=not args.no_progress,
            )
            return summary.line()

    try:
        line = asyncio.run(run())
    except recordings.RecordingError as exc:
        return _fail(str(exc), 2, "predict-recording")
    except VitapesError as exc:
        return _fail(f"the server answered {exc}", 1, "predict-recording")
    except httpx.TransportError as exc:
        return _fail(f"cannot reach {args.url}: {exc!r}", 1, "predict-recording")
    except KeyboardInterrupt:
        return _fail(
            f"interrupted; {args.out} holds what was computed: the same command goes on", 130, "predict-recording"
        )
    sys.stdout.write(line + "\n")
    return 0
