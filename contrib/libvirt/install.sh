#!/bin/sh
# What the libvirt backend's tests need on Debian 12, as root (CI's .ci/run, or by hand):
# libvirtd with the QEMU driver, QEMU itself (guests run under TCG, no KVM needed), and
# what building libvirt-python from PyPI needs (libvirt-dev, pkg-config, a C compiler).
# Then the QEMU driver's user (created by libvirt-daemon-system's maintainer scripts,
# which we do without: they want systemd) and, only where there is none yet, a qemu.conf
# for a test host: guests as root, their console to a file (no virtlogd), no namespaces.
# tests/system/test_libvirt.py starts and stops its own libvirtd; nothing is started here.
set -eu
if [ "$(id -u)" != 0 ]; then
    echo "contrib/libvirt/install.sh: must run as root" >&2
    exit 1
fi
packages="libvirt-daemon libvirt-daemon-driver-qemu libvirt-clients qemu-system-x86 libvirt-dev pkg-config gcc python3-dev"
missing=""
for pkg in $packages; do
    dpkg-query -W -f '${Status}' "$pkg" 2>/dev/null | grep -q "ok installed" || missing="$missing $pkg"
done
if [ -n "$missing" ]; then
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -q
    # shellcheck disable=SC2086 # one word per package
    apt-get install -y -q --no-install-recommends -o DPkg::Lock::Timeout=300 $missing
fi
if ! getent passwd libvirt-qemu >/dev/null; then
    useradd --system --user-group --no-create-home --home-dir /var/lib/libvirt \
        --shell /usr/sbin/nologin libvirt-qemu
fi
if [ ! -e /etc/libvirt/qemu.conf ]; then
    mkdir -p /etc/libvirt
    cat > /etc/libvirt/qemu.conf <<'CONF'
# Written by viresad's contrib/libvirt/install.sh for a test host (no qemu.conf was there):
# guests run as root, their console goes to a file (no virtlogd), no mount namespaces.
user = "root"
group = "root"
swtpm_user = "root"
swtpm_group = "root"
stdio_handler = "file"
namespaces = []
CONF
fi
echo "libvirt: libvirtd $(/usr/sbin/libvirtd --version | awk '{print $NF}'), $(qemu-system-x86_64 --version | head -n 1)"
