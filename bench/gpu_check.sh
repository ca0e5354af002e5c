#!/usr/bin/env bash
# One GPU check for a lent machine (an H100 via the device tool), under 5 minutes:
#   1. engine rows: onnxruntime CUDA fp32, TensorRT fp32 and fp16, at batch 1/8/64/256 (bench.engine --gpu);
#   2. the service at saturation on the GPU (auto picks the GPU provider), 64 clients, 20 s.
# Needs onnxruntime-gpu (or onnxruntime with the CUDA/TensorRT providers) importable; on a machine that
# reaches no package index, carry its wheels (see the device tool's notes) and put them on PYTHONPATH.
# Writes everything under ${OUT:-out/gpu}.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-out/gpu}
PY=${PY:-python3}
mkdir -p "$OUT"
$PY -c "import onnxruntime as o; p = o.get_available_providers(); print(o.__version__, p); assert 'CUDAExecutionProvider' in p" \
  | tee "$OUT/providers.txt"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"

test -d data/bench || $PY -m model_export synth --out data/bench --n 64 --seed 7 --workers 8
timeout 150 $PY -m bench.engine --gpu --bundle models/vitapes-tag-synth --images data/bench --out "$OUT" \
  --batches 1,8,64,256 --repeats 10 | tee "$OUT/engines.md"

PORT=18000
VITAPES_PORT=$PORT VITAPES_MAX_BATCH_SIZE=64 VITAPES_MAX_PAIRS_PER_REQUEST=8 VITAPES_MAX_QUEUE_PAIRS=1024 \
  VITAPES_MAX_DELAY_MS=2 VITAPES_ENGINE_WORKERS=2 $PY -m service >"$OUT/server.log" 2>&1 &
SERVER=$!
trap 'kill $SERVER 2>/dev/null || true' EXIT
for _ in $(seq 1 120); do curl -fsS "http://127.0.0.1:$PORT/health/ready" >/dev/null 2>&1 && break; sleep 1; done
curl -fsS "http://127.0.0.1:$PORT/model" | $PY -c "import json,sys; print(json.load(sys.stdin)['engine'])" | tee "$OUT/engine.txt"
timeout 60 $PY -m bench.loadtest --url "http://127.0.0.1:$PORT" --images data/bench --concurrency 64 --duration 20 \
  --pairs-per-request 8 --out "$OUT/saturation" --quiet
cp "$OUT/saturation/loadtest.json" "$OUT/saturation.json"
kill -TERM $SERVER; wait $SERVER || true
echo "gpu check done: $OUT"
