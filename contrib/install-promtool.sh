#!/usr/bin/env bash
# Install promtool, which tests/unit/test_contrib.py uses to check and unit-test
# contrib/prometheus/viresad-rules.yml. It comes from Debian's `prometheus` package
# (/usr/bin/promtool; Debian 12 has 2.42). Exits 0 when promtool is there, 1 (with the
# reason on stderr) when it cannot be installed; the tests then skip and say why.
# Usage: sudo contrib/install-promtool.sh
set -euo pipefail

if command -v promtool >/dev/null; then
    echo "promtool: found $(command -v promtool) ($(promtool --version 2>&1 | head -n 1))"
    exit 0
fi
if [[ "$(id -u)" != 0 ]]; then
    echo "promtool: missing; run as root to apt-get install Debian's prometheus package" >&2
    exit 1
fi
if ! command -v apt-get >/dev/null; then
    echo "promtool: missing and no apt-get here; install Prometheus' promtool by hand" >&2
    exit 1
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update
apt-get install -y --no-install-recommends prometheus
# The package also enables and starts a Prometheus server; a machine that only checks rules
# needs none, so the one this script brought in is stopped and disabled (where systemd runs).
if [[ -d /run/systemd/system ]]; then
    systemctl disable --now prometheus.service || true
fi
echo "promtool: installed $(promtool --version 2>&1 | head -n 1)"
