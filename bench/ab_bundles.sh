#!/usr/bin/env bash
# Two bundles through /predict, one A-B-B-A run of bench.loadtest on this machine: each bundle is
# served alone by the working tree's `python -m service` (VITAPES_MODEL_DIR, runtime `auto`), on
# 127.0.0.1, one server at a time, at the closed-loop concurrency given (default 8 clients, 8 pairs
# a request). Every figure lands in OUT/<order>-<A|B>/ and OUT/summary.json (pairs/s per run, B/A).
# AB_ENV_A / AB_ENV_B: NAME=VALUE settings (space-separated) for that side's server only, to compare
# settings on one bundle.
#     [AB_ENV_A="VITAPES_X=1"] [AB_ENV_B=...] bash bench/ab_bundles.sh BUNDLE_A BUNDLE_B OUT_DIR [CONCURRENCY] [SECONDS]
set -euo pipefail
a=${1:?usage: bench/ab_bundles.sh BUNDLE_A BUNDLE_B OUT_DIR [CONCURRENCY] [SECONDS]}
b=${2:?usage: bench/ab_bundles.sh BUNDLE_A BUNDLE_B OUT_DIR [CONCURRENCY] [SECONDS]}
out=${3:?usage: bench/ab_bundles.sh BUNDLE_A BUNDLE_B OUT_DIR [CONCURRENCY] [SECONDS]}
clients=${4:-8}
seconds=${5:-20}
root=$(git rev-parse --show-toplevel)
py="$root/.venv/bin/python"
port=18433
mkdir -p "$out"

run() {  # run ORDER A|B BUNDLE
  local order=$1 which=$2 bundle=$3 data pid side_env
  data=$(mktemp -d /tmp/vitapes-abb-data.XXXXXX)
  side_env="AB_ENV_$which"
  # shellcheck disable=SC2086  # word splitting wanted: one NAME=VALUE a word
  env ${!side_env:-} VITAPES_MODEL_DIR="$bundle" VITAPES_PORT=$port VITAPES_GRPC_PORT=0 VITAPES_DATA_DIR="$data" \
    "$py" -m service >"$out/$order-$which.server.log" 2>&1 &
  pid=$!
  for _ in $(seq 1 240); do
    curl -fs "http://127.0.0.1:$port/health/ready" >/dev/null 2>&1 && break
    sleep 1
  done
  "$py" -m bench.loadtest --url "http://127.0.0.1:$port" --concurrency "$clients" --duration "$seconds" \
    --warmup 5 --pairs-per-request 8 --images "$root/examples" --quiet --out "$out/$order-$which"
  curl -fs "http://127.0.0.1:$port/model" >"$out/$order-$which/model.json" || true
  kill -TERM "$pid"
  wait "$pid" || true
  rm -rf "$data"
}

run 1 A "$a"
run 2 B "$b"
run 3 B "$b"
run 4 A "$a"

"$py" - "$out" <<'EOF'
import json
import statistics
import sys
from pathlib import Path

out = Path(sys.argv[1])
runs = {}
for folder in sorted(p for p in out.iterdir() if p.is_dir()):
    level = json.loads((folder / "loadtest.json").read_text())["levels"][0]
    model = json.loads((folder / "model.json").read_text()) if (folder / "model.json").exists() else {}
    runs[folder.name] = {
        "pairs_per_s": level["pairs_per_s"],
        "p50_ms": level["latency_ms"]["p50"] if "latency_ms" in level else level.get("p50"),
        "p99_ms": level["latency_ms"]["p99"] if "latency_ms" in level else level.get("p99"),
        "errors": level.get("errors"),
        "model": {k: model.get(k) for k in ("name", "version", "engine")},
    }
a = [r["pairs_per_s"] for k, r in runs.items() if k.endswith("-A") and r["pairs_per_s"]]
b = [r["pairs_per_s"] for k, r in runs.items() if k.endswith("-B") and r["pairs_per_s"]]
summary = {"runs": runs, "ratio_b_over_a": round(statistics.mean(b) / statistics.mean(a), 3) if a and b else None}
(out / "summary.json").write_text(json.dumps(summary, indent=2))
print(json.dumps(summary, indent=2))
EOF
