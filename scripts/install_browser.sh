#!/usr/bin/env bash
# Install what the browser tests (tests/test_viewer.py) and scripts/screenshots.py need:
# Debian's Chromium (+ fonts) and Playwright (the Python driver only: `playwright install`
# downloads a browser of its own and fails offline; we drive /usr/bin/chromium instead).
#
#   scripts/install_browser.sh [VENV]     (default: .venv)
#
# Idempotent and quiet: does nothing when both are present. Always exits 0: where the install
# fails, the browser tests skip and say why.
set -u
VENV=${1:-.venv}
PY="$VENV/bin/python"
log=$(mktemp -t install_browser.XXXXXX)
trap 'rm -f "$log"' EXIT
say() { echo "install_browser: $*" >&2; }

SUDO=""
if [ "$(id -u)" != 0 ]; then
    if command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then SUDO="sudo -n"; fi
fi

if ! [ -x /usr/bin/chromium ]; then
    if command -v apt-get >/dev/null 2>&1 && { [ "$(id -u)" = 0 ] || [ -n "$SUDO" ]; }; then
        export DEBIAN_FRONTEND=noninteractive
        if $SUDO apt-get update -qq >"$log" 2>&1 &&
           $SUDO apt-get install -y -qq --no-install-recommends chromium fonts-dejavu-core \
               fonts-liberation >>"$log" 2>&1; then
            :
        else
            say "apt-get install chromium failed (the browser tests will skip):"
            tail -n 5 "$log" >&2
        fi
    else
        say "no apt-get or no root: not installing chromium (the browser tests will skip)"
    fi
fi

if [ -x "$PY" ]; then
    if ! "$PY" -c "import playwright" >/dev/null 2>&1; then
        if ! "$PY" -m pip install -q --disable-pip-version-check playwright >"$log" 2>&1; then
            say "pip install playwright failed (the browser tests will skip):"
            tail -n 5 "$log" >&2
        fi
    fi
else
    say "no Python at $PY: not installing playwright"
fi
exit 0
