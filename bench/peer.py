"""The baseline a new user would write: a plain FastAPI server that runs one ONNX Runtime fp32 session
once per request (no batching, no queue), and a side-by-side comparison against our service.

    python -m bench.peer serve --bundle models/vitapes-tag-synth --port 8100
    python -m bench.peer compare --url http://127.0.0.1:8000 --bundle models/vitapes-tag-synth --out out/peer

`compare` starts the peer itself on a free loopback port, then runs the same closed-loop load
(bench.loadtest, same image pairs) against ours and the peer, alternating per concurrency level so
drift hits both alike, and reports ours/peer pairs/s at each level. Run it while nothing else loads
the machine; the two servers are never loaded at the same time.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from pydantic import BaseModel

from bench import loadtest


class Pair(BaseModel):
    visual: str
    tactile: str


class Body(BaseModel):  # the peer's /predict body: a module-level model, so FastAPI reads it as the JSON body
    pairs: list[Pair]
    top_k: int = 3


def create_peer_app(bundle_dir: Path, threads: int) -> Any:
    """JSON /predict like ours (base64 pairs), computed one request at a time by ORT fp32 (the
    service's own engine class, without its batcher)."""
    from fastapi import FastAPI

    from service.engines.onnxruntime_engine import OnnxRuntimeEngine
    from vitapes_bundle.bundle import load_bundle
    from vitapes_bundle.outputs import softmax
    from vitapes_bundle.preprocess import preprocess_image

    bundle = load_bundle(bundle_dir)
    engine = OnnxRuntimeEngine(bundle, bundle.model_path, "fp32", ["CPUExecutionProvider"], threads)
    heads = bundle.manifest.outputs.heads
    app = FastAPI(title="plain per-request ViTaPEs server (baseline)")

    @app.post("/predict")
    def predict(body: Body) -> dict[str, Any]:  # a plain def: FastAPI runs it in its thread pool
        started = time.perf_counter()
        v = np.stack([preprocess_image(base64.b64decode(p.visual), bundle.visual_spec) for p in body.pairs])
        t = np.stack([preprocess_image(base64.b64decode(p.tactile), bundle.tactile_spec) for p in body.pairs])
        computed = time.perf_counter()
        outs = engine.infer({"visual": v, "tactile": t})
        inference_ms = (time.perf_counter() - computed) * 1000
        results = []
        for b in range(len(v)):
            preds = {}
            for h in heads:
                probs = softmax(outs[h.onnx_name][b])
                preds[h.name] = [
                    {"label": h.labels[j], "score": float(probs[j])} for j in np.argsort(-probs)[: body.top_k]
                ]
            results.append({"predictions": preds, "matches": []})
        # The same response shape as ours (no gallery, no queue), so the same client reads both.
        timing = {
            "queue_ms": 0.0,
            "inference_ms": inference_ms,
            "batch_size": len(v),
            "total_ms": (time.perf_counter() - started) * 1000,
        }
        return {
            "model": {"name": bundle.name, "version": bundle.manifest.version},
            "results": results,
            "timing": timing,
        }

    @app.get("/health/ready")
    def ready() -> dict[str, str]:
        return {"status": "ready"}

    @app.get("/model")
    def model() -> dict[str, Any]:
        return {
            "name": bundle.name,
            "version": bundle.manifest.version,
            "engine": {"runtime": "onnxruntime", "precision": "fp32", "batching": "none (per request)"},
        }

    @app.get("/stats")
    def stats() -> dict[str, Any]:
        return {}

    return app


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_peer(bundle: str, threads: int) -> tuple[subprocess.Popen[bytes], str]:
    port = free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "bench.peer",
            "serve",
            "--bundle",
            bundle,
            "--port",
            str(port),
            "--threads",
            str(threads),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    url = f"http://127.0.0.1:{port}"
    if loadtest.wait_ready(url, 60):
        return proc, url
    proc.kill()
    raise SystemExit("the peer server did not become ready within 60 s")


def level(url: str, images: str, concurrency: int, duration: float, out: Path) -> dict[str, Any]:
    args = loadtest.parse_args(
        [
            "--url",
            url,
            "--images",
            images,
            "--concurrency",
            str(concurrency),
            "--duration",
            str(duration),
            "--out",
            str(out),
            "--quiet",
        ]
    )
    report = asyncio.run(loadtest.run(args))
    result: dict[str, Any] = report["levels"][0]
    return result


def compare(args: argparse.Namespace) -> dict[str, Any]:
    if not loadtest.is_loopback(args.url):
        raise SystemExit("bench.peer compares loopback servers only")
    ours_engine = httpx.get(f"{args.url}/model", timeout=10).json().get("engine", {})
    proc, peer_url = start_peer(args.bundle, args.threads)
    rows = []
    try:
        for c in [int(x) for x in args.concurrency.split(",")]:
            ours = level(args.url, args.images, c, args.duration, Path(args.out) / f"ours_c{c}")
            peer = level(peer_url, args.images, c, args.duration, Path(args.out) / f"peer_c{c}")
            for name, result in (("ours", ours), ("peer", peer)):
                if not result["ok"]:
                    raise SystemExit(f"{name} answered no request with 200 at {c} clients: {result['errors']}")
            rows.append(
                {
                    "concurrency": c,
                    "ours_pairs_per_s": ours["pairs_per_s"],
                    "peer_pairs_per_s": peer["pairs_per_s"],
                    "ratio": round(ours["pairs_per_s"] / max(peer["pairs_per_s"], 1e-9), 2),
                    "ours_p50_ms": ours["latency_ms"]["p50"],
                    "peer_p50_ms": peer["latency_ms"]["p50"],
                    "ours_p99_ms": ours["latency_ms"]["p99"],
                    "peer_p99_ms": peer["latency_ms"]["p99"],
                    "ours_errors": ours["errors"],
                    "peer_errors": peer["errors"],
                }
            )
            sys.stderr.write(f"concurrency {c}: ours {ours['pairs_per_s']} pairs/s, peer {peer['pairs_per_s']}\n")
    finally:
        proc.terminate()
        proc.wait(timeout=20)
    return {
        "ours": args.url,
        "ours_engine": {k: ours_engine.get(k) for k in ("runtime", "precision", "reason")},
        "peer": "plain FastAPI, onnxruntime fp32 session once per request",
        "threads": args.threads,
        "duration_s": args.duration,
        "rows": rows,
    }


def markdown(report: dict[str, Any]) -> str:
    lines = [
        "| clients | ours pairs/s | peer pairs/s | ours/peer | ours p50 / p99 ms | peer p50 / p99 ms |",
        "|---|---|---|---|---|---|",
    ]
    for r in report["rows"]:
        lines.append(
            f"| {r['concurrency']} | {r['ours_pairs_per_s']} | {r['peer_pairs_per_s']} | **{r['ratio']}x** | "
            f"{r['ours_p50_ms']} / {r['ours_p99_ms']} | {r['peer_p50_ms']} / {r['peer_p99_ms']} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m bench.peer", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = p.add_subparsers(dest="verb", required=True)
    s = sub.add_parser("serve", help="run the plain per-request server")
    c = sub.add_parser("compare", help="ours against the plain server, side by side")
    for q in (s, c):
        q.add_argument("--bundle", default="models/vitapes-tag-synth")
        q.add_argument("--threads", type=int, default=int(os.environ.get("VITAPES_INTRA_OP_THREADS", "0")) or 2)
    s.add_argument("--port", type=int, default=8100)
    c.add_argument("--url", default="http://127.0.0.1:8000", help="our running service")
    c.add_argument("--concurrency", default="1,8,32")
    c.add_argument("--duration", type=float, default=15.0)
    c.add_argument("--images", default="data/eval_gelsight")
    c.add_argument("--out", default="out/peer")
    args = p.parse_args(argv)
    if args.verb == "serve":
        import uvicorn

        uvicorn.run(
            create_peer_app(Path(args.bundle), args.threads), host="127.0.0.1", port=args.port, log_level="warning"
        )
        return 0
    report = compare(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "peer.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "peer.md").write_text(markdown(report))
    sys.stdout.write(markdown(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
