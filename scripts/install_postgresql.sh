#!/bin/sh
# Make sure a PostgreSQL server (initdb, pg_ctl) is installed for the database tests: each test
# run starts its own throwaway cluster from these binaries (tests/conftest.py), so nothing needs
# to be running. Debian's package puts them in /usr/lib/postgresql/N/bin.
#
#   scripts/install_postgresql.sh          # install if missing (needs root and apt-get)
#   scripts/install_postgresql.sh --check  # only report; exit 1 if missing
set -eu

find_initdb() {
    command -v initdb 2>/dev/null || ls /usr/lib/postgresql/*/bin/initdb 2>/dev/null | sort -V | tail -n 1
}

INITDB="$(find_initdb || true)"
if [ -n "$INITDB" ] && [ -x "$INITDB" ]; then
    echo "postgresql: $("$INITDB" --version) at $(dirname "$INITDB")"
    exit 0
fi
if [ "${1:-}" = "--check" ]; then
    echo "postgresql: missing (no initdb); run scripts/install_postgresql.sh as root" >&2
    exit 1
fi
"$(dirname "$0")/apt_install.sh" postgresql postgresql
INITDB="$(find_initdb || true)"
if [ -n "$INITDB" ] && [ -x "$INITDB" ]; then
    echo "postgresql: $("$INITDB" --version) at $(dirname "$INITDB")"
else
    echo "postgresql: the package installed but initdb is missing" >&2
    exit 1
fi
