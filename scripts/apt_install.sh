#!/bin/sh
# Install Debian packages the tests need, the way a user would: apt-get as root (or through sudo).
# One rule for every install script of scripts/ (Chromium, PostgreSQL).
#
#   scripts/apt_install.sh WHAT PACKAGE...   # WHAT names the need in messages
set -eu

WHAT="$1"
shift
if ! command -v apt-get >/dev/null 2>&1; then
    echo "$WHAT: missing, and apt-get is not available: install $*" >&2
    exit 1
fi
SUDO=""
if [ "$(id -u)" -ne 0 ]; then
    if command -v sudo >/dev/null 2>&1; then
        SUDO="sudo"
    else
        echo "$WHAT: missing; run as root: apt-get update && apt-get install -y $*" >&2
        exit 1
    fi
fi
echo "$WHAT: installing Debian's package (apt-get install -y $*)"
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "$@"
