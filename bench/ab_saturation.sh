#!/usr/bin/env bash
# The service before and after a change, in one A-B-B-A run of bench.saturation on this machine:
# A is the commit given (checked out in a temporary worktree), B the working tree. Each server runs
# the shipped default with the same settings, on 127.0.0.1, one at a time; every figure lands in
# OUT/<order>-<A|B>/ and OUT/summary.json (saturation ratio and concurrency-1 gap per run).
#     bash bench/ab_saturation.sh 6183c44 out/ab_saturation
set -euo pipefail
base=${1:?usage: bench/ab_saturation.sh BASE_COMMIT OUT_DIR}
out=${2:?usage: bench/ab_saturation.sh BASE_COMMIT OUT_DIR}
root=$(git rev-parse --show-toplevel)
py="$root/.venv/bin/python"
tree_a=$(mktemp -d /tmp/vitapes-a.XXXXXX)
trap 'git -C "$root" worktree remove --force "$tree_a" >/dev/null 2>&1 || true' EXIT
git -C "$root" worktree add --detach "$tree_a" "$base" >/dev/null
# The gRPC stubs are generated at setup, not tracked: the base takes this tree's (same proto).
cp "$root"/service/api/proto/kserve_v2_pb2.py* "$tree_a/service/api/proto/" 2>/dev/null || true
mkdir -p "$out"
port=18431

run() {  # run ORDER A|B TREE
  local order=$1 which=$2 tree=$3 data log pid
  data=$(mktemp -d /tmp/vitapes-ab-data.XXXXXX)
  log="$out/$order-$which.server.log"
  (cd "$tree" && PYTHONPATH="$tree" VITAPES_PORT=$port VITAPES_GRPC_PORT=0 VITAPES_DATA_DIR="$data" \
    VITAPES_ENGINE_PROBE=off exec "$py" -m service) >"$log" 2>&1 &
  pid=$!
  for _ in $(seq 1 180); do
    curl -fs "http://127.0.0.1:$port/health/ready" >/dev/null 2>&1 && break
    sleep 1
  done
  (cd "$tree" && PYTHONPATH="$tree" "$py" -m bench.saturation --url "http://127.0.0.1:$port" \
    --bundle models/vitapes-tag-synth --images "$root/examples" --rounds 1 --duration 10 \
    --out "$root/$out/$order-$which")
  kill -TERM "$pid"
  wait "$pid" || true
  rm -rf "$data"
}

run 1 A "$tree_a"
run 2 B "$root"
run 3 B "$root"
run 4 A "$tree_a"
"$py" - "$out" <<'PY'
import json, sys
from pathlib import Path
from statistics import mean

out = Path(sys.argv[1])
runs = {}
for d in sorted(p for p in out.iterdir() if p.is_dir()):
    report = json.loads((d / "saturation.json").read_text())
    r = report["rounds"][0]
    runs[d.name] = {
        "engine": report["engine"],
        "service_pairs_per_s": r["service_pairs_per_s"],
        "saturation_ratio": r["saturation_ratio"],
        "service_c1_p50_ms": r["service_c1_p50_ms"],
        "concurrency_1_gap_ms": r["concurrency_1_gap_ms"],
    }
side = {w: [v for k, v in runs.items() if k.endswith(w)] for w in ("-A", "-B")}
summary = {
    "runs": runs,
    "pairs_per_s_B_over_A": round(mean(v["service_pairs_per_s"] for v in side["-B"])
                                  / mean(v["service_pairs_per_s"] for v in side["-A"]), 3),
    "c1_gap_ms_B_minus_A": round(mean(v["concurrency_1_gap_ms"] for v in side["-B"])
                                 - mean(v["concurrency_1_gap_ms"] for v in side["-A"]), 2),
    "c1_p50_ms_B_minus_A": round(mean(v["service_c1_p50_ms"] for v in side["-B"])
                                 - mean(v["service_c1_p50_ms"] for v in side["-A"]), 2),
}
(out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
print(json.dumps(summary, indent=1))
PY
