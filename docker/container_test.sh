#!/usr/bin/env bash
# Build the real image (podman/buildah, no Docker engine needed), run its own command, wait for
# readiness, post a real image pair to /predict, check the answer, stop it with SIGTERM; run it again
# with VITAPES_MODEL_DIR set to the grasp model (a camera frame and two GelSight jaws per grasp), and
# with the shared gallery against a real PostgreSQL (register, match, stored); every run as the k8s
# Deployment runs it (no capabilities, nothing written outside /tmp and /data); clean up.
# See ../shared/CONTAINER.md for why it runs this way on these machines.
set -euo pipefail
cd "$(dirname "$0")/.."

IMAGE=vitapes:container-test
BASE=docker.io/library/debian:bookworm-slim
PY=${PY:-.venv/bin/python}
WORK=$(mktemp -d)
CTR=""
SERVER_PID=""
PGROOT=""
PGBIN=""
started=$(date +%s)

cleanup() {
  if [ -n "$SERVER_PID" ] && kill -0 "$SERVER_PID" 2>/dev/null; then kill -KILL "$SERVER_PID" || true; fi
  if [ -n "$PGROOT" ]; then
    runuser -u postgres -- "$PGBIN/pg_ctl" -D "$PGROOT/data" -m immediate stop >/dev/null 2>&1 || true
    rm -rf "$PGROOT"
  fi
  if [ -n "$CTR" ]; then buildah umount "$CTR" >/dev/null 2>&1 || true; buildah rm "$CTR" >/dev/null 2>&1 || true; fi
  podman rmi -f "$IMAGE" >/dev/null 2>&1 || true
  rm -rf "$WORK"
}
trap cleanup EXIT

need_tools() {
  command -v podman >/dev/null && command -v buildah >/dev/null && command -v debootstrap >/dev/null
}
if ! need_tools; then
  echo "== installing podman, buildah, debootstrap"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq podman buildah debootstrap >/dev/null
fi

if ! podman image exists "$BASE"; then
  echo "== making the base image $BASE with debootstrap"
  debootstrap --variant=minbase bookworm "$WORK/rootfs" http://deb.debian.org/debian >/dev/null
  tar -C "$WORK/rootfs" -c . | podman import - "$BASE" >/dev/null
  rm -rf "$WORK/rootfs"
fi

echo "== building $IMAGE"
podman build --isolation=chroot --network=host \
  --volume /etc/ssl/certs:/host-certs:ro --build-arg PIP_CERT=/host-certs/ca-certificates.crt \
  -f docker/Dockerfile -t "$IMAGE" . >"$WORK/build.log" 2>&1 || { tail -40 "$WORK/build.log"; exit 1; }
size=$(podman image inspect --format '{{.Size}}' "$IMAGE")
echo "image size: $((size / 1024 / 1024)) MiB"

# The image's own command, with its own environment and user, run by buildah under chroot.
CMD=$(podman image inspect --format '{{join .Config.Cmd " "}}' "$IMAGE")
free_port() { $PY -c "import socket; s=socket.socket(); s.bind(('127.0.0.1', 0)); print(s.getsockname()[1])"; }
CTR=$(buildah from "$IMAGE")
MNT=$(buildah mount "$CTR")
RUN_TMP="$WORK/run-tmp"    # the container's /tmp and /data (start_image)
RUN_DATA="$WORK/run-data"

start_image() {  # start_image LOG [-e NAME=VALUE ...]: run the image's command, wait for readiness
  local log=$1; shift
  PORT=$(free_port)
  GRPC_PORT=$(free_port)
  echo "== running '$CMD' on 127.0.0.1:$PORT (gRPC $GRPC_PORT) $*"
  # Run as the k8s Deployment does: every capability dropped, and a read-only root with only /tmp
  # and /data writable. buildah run has no --read-only, so /tmp and /data are fresh folders bound
  # from here (as emptyDirs are), and stop_image checks that nothing else in the image changed.
  rm -rf "$RUN_TMP" "$RUN_DATA"
  mkdir -p "$RUN_TMP" "$RUN_DATA"
  chmod 1777 "$RUN_TMP"
  chown "$(awk -F: '$1 == "vitapes" {print $3}' "$MNT/etc/passwd")" "$RUN_DATA"  # the image's user, by uid
  touch "$WORK/run-started"
  # The server's own exit code goes to a file: buildah itself has exited non-zero (a Go trace)
  # after a clean server exit on these machines, and that is not the image's fault.
  buildah run --isolation=chroot --network=host --user vitapes --cap-drop=ALL -e VITAPES_HOST=127.0.0.1 -e VITAPES_PORT="$PORT" \
    -e VITAPES_GRPC_PORT="$GRPC_PORT" \
    -v "$RUN_TMP:/tmp" -v "$RUN_DATA:/data" \
    "$@" "$CTR" -- sh -c "$CMD & echo \$! > /tmp/server.pid; wait \$!; echo \$? > /tmp/server.rc" >"$log" 2>&1 &
  RUNNER=$!
  for _ in $(seq 1 120); do
    if curl -fsS "http://127.0.0.1:$PORT/health/ready" >/dev/null 2>&1; then break; fi
    if ! kill -0 "$RUNNER" 2>/dev/null; then echo "the container exited:"; cat "$log"; exit 1; fi
    sleep 1
  done
  curl -fsS "http://127.0.0.1:$PORT/health/ready" >/dev/null || { echo "not ready:"; tail -20 "$log"; exit 1; }
  SERVER_PID=$(cat "$RUN_TMP/server.pid")
  [ "$(stat -c %U "/proc/$SERVER_PID")" != root ] || { echo "the server runs as root"; exit 1; }
}

stop_image() {  # SIGTERM, a clean exit within the drain time, exit code 0
  local log=$1
  echo "== SIGTERM"
  kill -TERM "$SERVER_PID"
  for _ in $(seq 1 40); do kill -0 "$SERVER_PID" 2>/dev/null || break; sleep 0.5; done
  if kill -0 "$SERVER_PID" 2>/dev/null; then echo "did not stop on SIGTERM"; exit 1; fi
  for _ in $(seq 1 20); do [ -s "$RUN_TMP/server.rc" ] && break; sleep 0.5; done
  rc=$(cat "$RUN_TMP/server.rc" 2>/dev/null || echo "unknown (no exit code written)")
  [ "$rc" = 0 ] || { echo "the server's exit code after SIGTERM: $rc"; tail -20 "$log"; exit 1; }
  wait "$RUNNER" && runner_rc=0 || runner_rc=$?
  [ "$runner_rc" = 0 ] || echo "note: buildah run exited $runner_rc after the server exited 0"
  SERVER_PID=""
  read_only_root
}

read_only_root() {  # nothing in the image's root changed while it ran, but what buildah itself binds
  local written
  written=$(cd "$MNT" && find . -xdev -newer "$WORK/run-started" \
    ! -path ./tmp ! -path ./data ! -path ./etc/hosts ! -path ./etc/resolv.conf ! -path ./etc/hostname \
    ! -path ./run ! -path './run/.containerenv' ! -path ./etc ! -path . | head -20)
  [ -z "$written" ] || { echo "the server wrote outside /tmp and /data (a read-only root would refuse):"; echo "$written"; exit 1; }
  echo "read-only root: nothing written outside /tmp and /data"
}

start_image "$WORK/server.log" -e VITAPES_API_KEY=ct  # the key for the repository's load below
echo "== posting a real image pair"
$PY -m model_export synth --out "$WORK/pair" --n 1 --seed 5 --contacts 1 --test-fraction 0 --workers 1 >/dev/null 2>&1
V=$(ls "$WORK"/pair/*/video_frame/*.jpg | head -1)
T=$(ls "$WORK"/pair/*/gelsight_frame/*.jpg | head -1)
curl -fsS -X POST "http://127.0.0.1:$PORT/predict" -F "visual=@$V" -F "tactile=@$T" -F matches=3 >"$WORK/answer.json"
$PY - "$WORK/answer.json" <<'PY'
import json, sys
answer = json.load(open(sys.argv[1]))
result = answer["results"][0]
assert set(result["predictions"]) == {"category", "hardness", "texture"}, result
assert len(result["predictions"]["category"]) == 3 and len(result["matches"]) == 3, result
assert answer["timing"]["batch_size"] == 1
print("answer:", result["predictions"]["category"][0], "| model", answer["model"])
PY
echo "== KServe v2 over gRPC: the same pair's tensors through tritonclient.grpc"
$PY - "$GRPC_PORT" "$V" "$T" <<'PY'
import sys
import numpy as np
import tritonclient.grpc as tc
from vitapes_bundle.bundle import load_bundle
from vitapes_bundle.preprocess import preprocess_image

client = tc.InferenceServerClient(f"127.0.0.1:{sys.argv[1]}")
assert client.is_server_ready()
bundle = load_bundle("models/vitapes-tag-synth")
feeds = {"visual": preprocess_image(open(sys.argv[2], "rb").read(), bundle.visual_spec),
         "tactile": preprocess_image(open(sys.argv[3], "rb").read(), bundle.tactile_spec)}
inputs = []
for name, arr in feeds.items():
    inputs.append(tc.InferInput(name, [1, *arr.shape], "FP32"))
    inputs[-1].set_data_from_numpy(arr[None])
embedding = client.infer(bundle.name, inputs).as_numpy("embedding")
assert embedding.shape == (1, 384) and np.isfinite(embedding).all(), embedding.shape
print("gRPC infer: embedding", embedding.shape)
raw = []
for name, path in (("visual_raw", sys.argv[2]), ("tactile_raw", sys.argv[3])):
    raw.append(tc.InferInput(name, [1], "BYTES"))
    raw[-1].set_data_from_numpy(np.array([open(path, "rb").read()], dtype=np.object_))
from_raw = client.infer(bundle.name, raw).as_numpy("embedding")  # the server preprocesses the files
assert np.abs(from_raw - embedding).max() < 1e-3, np.abs(from_raw - embedding).max()
print("gRPC infer of the raw files: the same embedding")
PY
echo "== a WebSocket /stream of 10 frames, answered in order"
$PY - "$PORT" "$V" "$T" <<'PY'
import sys
from service.client import Pair, VitapesClient

with VitapesClient(f"http://127.0.0.1:{sys.argv[1]}") as client:
    answers = list(client.stream([Pair(sys.argv[2], sys.argv[3])] * 10, priority="realtime"))
assert [a.id for a in answers] == list(range(10)), answers
assert answers[-1].response is not None and all(a.dropped or a.response for a in answers), answers
print("stream:", sum(a.response is not None for a in answers), "computed,", sum(a.dropped for a in answers), "dropped")
PY
curl -fsS "http://127.0.0.1:$PORT/model" >"$WORK/model.json"
$PY - "$WORK/model.json" <<'PY'
import json, sys
engine = json.load(open(sys.argv[1]))["engine"]
# The image is runtime only (no torch): whatever auto picked must have loaded and be verified.
assert engine["verified"] is True, engine
print("engine:", engine["runtime"], engine["precision"], "|", engine["reason"])
PY
echo "== the web page, its examples and the offline docs ship in the image"
for path in / /static/app.js /static/style.css /examples/index.json /examples/synth-glass/tactile.png \
            /docs /redoc /docs-assets/swagger-ui-bundle.js /docs-assets/redoc.standalone.js; do
  curl -fsS -o /dev/null "http://127.0.0.1:$PORT$path" || { echo "GET $path failed"; exit 1; }
done
# The same server serves the Minimal material model and the grasp model too (the image's repository
# holds all three): for the grasp model a camera frame and the two gripper jaws' GelSight frames,
# with `model` naming it.
echo "== the models it serves"
curl -fsS "http://127.0.0.1:$PORT/models" >"$WORK/models.json"
$PY - "$WORK/models.json" <<'PY'
import json, sys
listed = json.load(open(sys.argv[1]))
states = {m["name"]: m["state"] for m in listed["models"]}
assert states == {"vitapes-tag-synth": "ready", "vitapes-tag-synth-minimal": "ready", "vitapes-grasp-synth": "ready"}, listed
assert listed["default"] == "vitapes-tag-synth", listed
print("models:", states, "| default", listed["default"])
PY
echo "== posting the same pair to the Minimal material model"
curl -fsS -X POST "http://127.0.0.1:$PORT/predict" -F model=vitapes-tag-synth-minimal -F "visual=@$V" -F "tactile=@$T" \
  -F matches=3 >"$WORK/minimal-answer.json"
$PY - "$WORK/minimal-answer.json" <<'PY'
import json, sys
answer = json.load(open(sys.argv[1]))
result = answer["results"][0]
assert answer["model"]["name"] == "vitapes-tag-synth-minimal", answer
assert set(result["predictions"]) == {"category", "hardness", "texture"} and len(result["matches"]) == 3, result
print("minimal answer:", result["predictions"]["category"][0], "| model", answer["model"])
PY
echo "== posting a real grasp (camera, jaw A, jaw B) to the grasp model"
$PY -m model_export synth --task grasp --out "$WORK/grasp" --n 1 --seed 5 --contacts 1 --test-fraction 0 --workers 1 >/dev/null 2>&1
$PY - "$WORK/grasp" <<'PY'
import sys
from pathlib import Path
import h5py
root = Path(sys.argv[1])
with h5py.File(next(root.glob("*.h5"))) as f:
    for key, name in (("kinectA_rgb_during", "cam.jpg"), ("gelsightA_during", "a.jpg"), ("gelsightB_during", "b.jpg")):
        (root / name).write_bytes(f["0"][key][()].tobytes())
PY
grasp() {
  curl -fsS -X POST "http://127.0.0.1:$PORT/predict" -F model=vitapes-grasp-synth -F "visual=@$WORK/grasp/cam.jpg" \
    -F "tactile=@$WORK/grasp/a.jpg" -F "tactile_b=@$WORK/grasp/b.jpg" -F matches=3 >"$1"
}
grasp "$WORK/grasp-answer.json"
code=$(curl -s -o /dev/null -w '%{http_code}' -X POST "http://127.0.0.1:$PORT/predict" -F model=vitapes-grasp-synth \
  -F "visual=@$WORK/grasp/cam.jpg" -F "tactile=@$WORK/grasp/a.jpg")
[ "$code" = 422 ] || { echo "a grasp without tactile_b answered $code, not 422"; exit 1; }
check_grasp() {
  $PY - "$1" <<'PY'
import json, sys
answer = json.load(open(sys.argv[1]))
result = answer["results"][0]
assert set(result["predictions"]) == {"grasp"}, result
assert {p["label"] for p in result["predictions"]["grasp"]} == {"success", "failure"}, result
assert len(result["matches"]) == 3 and answer["model"]["name"] == "vitapes-grasp-synth", answer
print("grasp answer:", result["predictions"]["grasp"][0], "| model", answer["model"])
PY
}
check_grasp "$WORK/grasp-answer.json"
echo "== reloading the grasp model while the server serves"
curl -fsS -X POST "http://127.0.0.1:$PORT/v2/repository/models/vitapes-grasp-synth/load" \
  -H "Authorization: Bearer ct" >"$WORK/reload.json"
$PY -c "import json,sys; m=json.load(open(sys.argv[1])); assert m['state']=='ready' and not m['error'], m; print('reloaded:', m['name'], m['version'], m['engine'])" "$WORK/reload.json"
grasp "$WORK/grasp-answer-2.json"
check_grasp "$WORK/grasp-answer-2.json"
stop_image "$WORK/server.log"

# The same image with the shared gallery, against a real PostgreSQL server started here.
echo "== a PostgreSQL server for the shared gallery"
bash tests/support/install_postgres.sh >/dev/null
PGBIN=$(dirname "$(ls /usr/lib/postgresql/*/bin/initdb | tail -1)")
PGROOT=$(mktemp -d /tmp/vitapes-ct-pg.XXXXXX)
chown postgres "$PGROOT"
PGPORT=$(free_port)
runuser -u postgres -- "$PGBIN/initdb" -D "$PGROOT/data" -U postgres --auth=trust --no-sync >/dev/null
runuser -u postgres -- "$PGBIN/pg_ctl" -D "$PGROOT/data" -l "$PGROOT/server.log" -w \
  -o "-p $PGPORT -k $PGROOT -c listen_addresses=127.0.0.1" start >/dev/null
GALLERY_URL="postgresql://postgres@127.0.0.1:$PGPORT/postgres"
start_image "$WORK/server-pg.log" -e VITAPES_GALLERY_URL="$GALLERY_URL" -e VITAPES_API_KEY=ct
$PY - "http://127.0.0.1:$PORT" "$GALLERY_URL" "$V" "$T" <<'PY'
import base64, sys
import httpx, psycopg
url, db, v, t = sys.argv[1:]
detail = httpx.get(f"{url}/health/ready").json()["detail"]["gallery"]
assert detail["backend"] == "postgresql" and detail["status"] == "ok", detail
b64 = lambda p: base64.b64encode(open(p, "rb").read()).decode()
item = {"id": "ct/ref-1", "label": "Rubber", "visual": b64(v), "tactile": b64(t)}
r = httpx.post(f"{url}/references", json={"items": [item]}, headers={"Authorization": "Bearer ct"}, timeout=60)
assert r.status_code == 201, r.text
body = {"pairs": [{"visual": item["visual"], "tactile": item["tactile"]}], "matches": 1}
assert httpx.post(f"{url}/predict", json=body, timeout=60).json()["results"][0]["matches"][0]["id"] == "ct/ref-1"
with psycopg.connect(db) as conn:
    assert conn.execute("SELECT id FROM vitapes_references").fetchall() == [("ct/ref-1",)]
print("shared gallery: registered, matched, stored in PostgreSQL")
PY
stop_image "$WORK/server-pg.log"
echo "container test passed in $(( $(date +%s) - started )) s (image $((size / 1024 / 1024)) MiB)"
