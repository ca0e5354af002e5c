#!/usr/bin/env bash
# Install Debian's chromium for the browser tests of the web page (Playwright drives it through
# executable_path; Playwright's own browser download is not used). Called by tests/support/browser.py
# when no chromium is found, and by .ci/run. Needs root (apt-get), like install_postgres.sh.
set -euo pipefail
if command -v chromium >/dev/null 2>&1; then
  exit 0
fi
echo "== installing chromium (Debian)"
apt-get update -qq
DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium >/dev/null
command -v chromium
