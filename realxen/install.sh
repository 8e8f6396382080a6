#!/usr/bin/env bash
# Install what the real-Xen suite needs on the host (Debian/Ubuntu): QEMU to boot Xen, and
# debootstrap, cpio and busybox-static to build the images (realxen/build.sh). Exits 0 when
# everything is there, 1 (with the reason on stderr) when it cannot be installed.
# Usage: sudo realxen/install.sh
set -euo pipefail

need=()
command -v qemu-system-x86_64 >/dev/null || need+=(qemu-system-x86)
command -v debootstrap >/dev/null || need+=(debootstrap)
command -v cpio >/dev/null || need+=(cpio)
[[ -x /bin/busybox ]] || need+=(busybox-static)
if [[ ${#need[@]} -eq 0 ]]; then
    echo "realxen: qemu-system-x86_64, debootstrap, cpio and busybox found"
    exit 0
fi
if [[ "$(id -u)" != 0 ]]; then
    echo "realxen: missing ${need[*]}; run as root to apt-get install them" >&2
    exit 1
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update
apt-get install -y --no-install-recommends "${need[@]}"
echo "realxen: installed ${need[*]}"
