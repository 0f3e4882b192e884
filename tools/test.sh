#!/usr/bin/env bash
# Installs (idempotent) and runs the test suite. Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/install.sh
# The viewer test drives Debian's chromium; install it when missing and we may (root, apt-get).
# Elsewhere the test skips and says why.
if [ ! -x /usr/bin/chromium ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; } >/dev/null \
      || echo "tools/test.sh: installing chromium failed; the viewer test will skip" >&2
  else
    echo "tools/test.sh: /usr/bin/chromium missing (needs root and apt-get to install); the viewer test will skip" >&2
  fi
fi
.venv/bin/python -m pytest "$@"
