#!/usr/bin/env bash
# Install the system part of the real two-tier testbed (viresad.testbed) on Debian/Ubuntu:
# PostgreSQL server binaries (initdb, postgres), from apt when none are found. The Python
# part is the project's `testbed` extra: pip install '.[testbed]'.
# Usage: sudo viresad/lab/testbed/install.sh
set -euo pipefail
cd "$(dirname "$0")/../../.."

have_pg() {
    # Debian puts the server in /usr/lib/postgresql/N/bin (not on PATH); a PATH entry such as
    # /usr/local/bin/postgres may be a symlink to it: resolve it and require initdb as well.
    local d
    for d in /usr/lib/postgresql/*/bin; do
        [[ -x "$d/initdb" && -x "$d/postgres" ]] && { echo "$d"; return 0; }
    done
    local p i
    p="$(command -v postgres || true)"; i="$(command -v initdb || true)"
    if [[ -n "$p" && -n "$i" ]]; then
        p="$(readlink -f "$p")"; i="$(readlink -f "$i")"
        [[ "$(dirname "$p")" == "$(dirname "$i")" ]] && { dirname "$p"; return 0; }
    fi
    return 1
}

if dir="$(have_pg)"; then
    echo "PostgreSQL server found in $dir ($("$dir/postgres" --version))"
else
    if [[ "$(id -u)" != 0 ]]; then
        echo "no PostgreSQL server binaries; run as root to apt-get install postgresql" >&2
        exit 1
    fi
    export DEBIAN_FRONTEND=noninteractive
    apt-get update
    # The package's own cluster is not needed (the testbed starts a private one): do not
    # let the maintainer scripts create or start it where no init system runs.
    apt-get install -y --no-install-recommends postgresql
    dir="$(have_pg)" || { echo "postgresql installed but no server binaries found" >&2; exit 1; }
    echo "installed PostgreSQL server in $dir"
fi
id postgres >/dev/null 2>&1 || { echo "no 'postgres' user: the server refuses root" >&2; exit 1; }

echo "PostgreSQL ready; the Python side comes with the project: pip install '.[testbed]'"
