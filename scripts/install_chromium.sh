#!/bin/sh
# Make sure Debian's Chromium is at /usr/bin/chromium for the browser tests
# (tests/test_web_browser.py drives it with Python Playwright; no browser is ever downloaded:
# never run `playwright install`).
#
#   scripts/install_chromium.sh          # install if missing (needs root and apt-get)
#   scripts/install_chromium.sh --check  # only report; exit 1 if missing
set -eu

CHROMIUM=/usr/bin/chromium

if [ -x "$CHROMIUM" ]; then
    echo "chromium: $("$CHROMIUM" --version 2>/dev/null || echo present) at $CHROMIUM"
    exit 0
fi
if [ "${1:-}" = "--check" ]; then
    echo "chromium: missing ($CHROMIUM); run scripts/install_chromium.sh as root" >&2
    exit 1
fi
"$(dirname "$0")/apt_install.sh" chromium chromium
if [ -x "$CHROMIUM" ]; then
    echo "chromium: $("$CHROMIUM" --version 2>/dev/null) at $CHROMIUM"
else
    echo "chromium: the package installed but $CHROMIUM is missing" >&2
    exit 1
fi
