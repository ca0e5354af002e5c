#!/usr/bin/env bash
# Install Debian's PostgreSQL server binaries for the tests (they start their own throw-away
# servers with initdb; the packaged cluster is not used). Called by tests/support/postgres.py when
# no initdb is found, and by .ci/run. Needs root (apt-get), like docker/container_test.sh for podman.
set -euo pipefail
if ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1; then
  exit 0
fi
echo "== installing postgresql (Debian)"
apt-get update -qq
DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends postgresql >/dev/null
# The package starts a cluster of its own on port 5432; the tests do not need it.
if command -v pg_ctlcluster >/dev/null; then
  for conf in /etc/postgresql/*/main; do
    [ -d "$conf" ] || continue
    version=$(basename "$(dirname "$conf")")
    pg_ctlcluster "$version" main stop >/dev/null 2>&1 || true
  done
fi
ls /usr/lib/postgresql/*/bin/initdb
