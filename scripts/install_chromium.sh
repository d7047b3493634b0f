#!/bin/sh
# Make sure Debian's Chromium is at /usr/bin/chromium for the browser tests
# (tests/test_web_browser.py drives it with Python Playwright; no browser is ever downloaded:
# never run `playwright install`), and NSS's certutil (libnss3-tools), with which
# tests/test_tls_browser.py makes Chromium trust the CA of `disco serve --tls self-signed`.
#
#   scripts/install_chromium.sh          # install what is missing (needs root and apt-get)
#   scripts/install_chromium.sh --check  # only report; exit 1 if anything is missing
set -eu

CHROMIUM=/usr/bin/chromium

missing=""
if [ -x "$CHROMIUM" ]; then
    echo "chromium: $("$CHROMIUM" --version 2>/dev/null || echo present) at $CHROMIUM"
else
    missing="chromium"
fi
if command -v certutil >/dev/null 2>&1; then
    echo "certutil: present at $(command -v certutil)"
else
    missing="$missing libnss3-tools"
fi
[ -z "$missing" ] && exit 0
if [ "${1:-}" = "--check" ]; then
    echo "chromium:${missing} missing; run scripts/install_chromium.sh as root" >&2
    exit 1
fi
# shellcheck disable=SC2086  # one word per package
"$(dirname "$0")/apt_install.sh" "chromium" $missing
if [ ! -x "$CHROMIUM" ]; then
    echo "chromium: the package installed but $CHROMIUM is missing" >&2
    exit 1
fi
if ! command -v certutil >/dev/null 2>&1; then
    echo "certutil: libnss3-tools installed but certutil is missing" >&2
    exit 1
fi
echo "chromium: $("$CHROMIUM" --version 2>/dev/null) at $CHROMIUM; certutil at $(command -v certutil)"
