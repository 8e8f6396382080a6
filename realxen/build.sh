#!/bin/sh
# Build the images viresad's real-Xen tests boot under QEMU (TCG), all from Debian 12 packages:
#   xen.elf    Xen 4.17 hypervisor (multiboot1 ELF, loaded with qemu -kernel)
#   vmlinuz    Debian's kernel, used for Dom0 and for the guests
#   dom0.cpio  Debian 12 minbase + xen-utils-4.17 + python3, as an uncompressed initramfs;
#              its /init does what xencommons does, mounts the 9p share on /mnt/host and
#              runs a tiny HTTP command server on port 8000 (realxen/xcmd.py)
#   guest image (inside dom0.cpio, /var/lib/xen/guest/): busybox initramfs whose CPU demand
#              follows `duty=PCT` and `sched=PCT@SEC,PCT@SEC,...` on the guest kernel command line
#   pylib/     cp311 manylinux wheels of viresad's dependencies, unpacked (Dom0's PYTHONPATH)
# Output: $VIRESAD_REALXEN_CACHE (default /var/cache/viresad-realxen)/img-KEY/, KEY a hash of the
# package versions and of the files in realxen/; a second run with the same KEY does nothing.
# Prints the image folder on its last line. Needs root, apt access, debootstrap, cpio, busybox-static.
set -eu
HERE=$(cd "$(dirname "$0")" && pwd)
CACHE=${VIRESAD_REALXEN_CACHE:-/var/cache/viresad-realxen}
PY=${VIRESAD_REALXEN_PYTHON:-python3}
export DEBIAN_FRONTEND=noninteractive LC_ALL=C
log() { echo "realxen-build: $*" >&2; }
for t in debootstrap cpio apt-get dpkg chroot gzip; do
  command -v $t >/dev/null 2>&1 || { log "missing $t: apt-get install -y debootstrap cpio busybox-static"; exit 3; }
done
[ -x /bin/busybox ] || { log "missing /bin/busybox: apt-get install -y busybox-static"; exit 3; }
[ "$(id -u)" = 0 ] || { log "needs root (debootstrap, chroot)"; exit 3; }

cand() { apt-cache policy "$1" 2>/dev/null | awk '/Candidate:/{print $2; exit}'; }
[ -n "$(cand xen-hypervisor-4.17-amd64)" ] && [ "$(cand xen-hypervisor-4.17-amd64)" != "(none)" ] || apt-get update -qq
KPKG=$(apt-cache depends linux-image-amd64 | awk '/Depends: linux-image-[0-9]/{print $2; exit}')   # exact flavour
KVER=${KPKG#linux-image-}
WHEELS="numpy psutil pyyaml prometheus-client"
VERS="$(cand xen-hypervisor-4.17-amd64) $(cand xen-utils-4.17) $KPKG $(cand "$KPKG") $(cand python3) $(dpkg-query -W -f '${Version}' busybox-static 2>/dev/null) $WHEELS"
KEY=$( (echo "$VERS"; cat "$HERE/build.sh" "$HERE/xcmd.py" "$HERE/dom0-init.sh" "$HERE/guest-init.sh") | sha256sum | cut -c1-16)
OUT=$CACHE/img-$KEY
if [ -f "$OUT/.done" ]; then log "cached: $OUT ($VERS)"; echo "$OUT"; exit 0; fi
log "building $OUT ($VERS)"
mkdir -p "$CACHE"; rm -rf "$OUT.tmp"; mkdir -p "$OUT.tmp"; cd "$OUT.tmp"

# 1. hypervisor + kernel, extracted from the .debs (not installed on this machine)
apt-get download -qq xen-hypervisor-4.17-amd64 "$KPKG"
mkdir x k; dpkg -x xen-hypervisor-4.17-amd64_*.deb x; dpkg -x "${KPKG}"_*.deb k
gunzip -c x/boot/xen-4.17-amd64.gz > xen.elf
cp "k/boot/vmlinuz-$KVER" vmlinuz

# 2. Dom0 root filesystem (debootstrap is cached separately: it is the slow part)
MIRROR=$(sed -n 's/^URIs: *//p' /etc/apt/sources.list.d/*.sources 2>/dev/null | head -n 1)
[ -n "$MIRROR" ] || MIRROR=$(awk '$1=="deb"{print $2; exit}' /etc/apt/sources.list /etc/apt/sources.list.d/*.list 2>/dev/null)
RKEY=$(echo "$VERS" | sha256sum | cut -c1-16)
ROOTTAR=$CACHE/rootfs-$RKEY.tar
if [ ! -f "$ROOTTAR" ]; then
  debootstrap --variant=minbase --include=xen-utils-4.17,xen-utils-common,kmod,busybox,iproute2,procps,python3 \
      bookworm rootfs "$MIRROR" >debootstrap.log 2>&1 || { tail -20 debootstrap.log >&2; exit 1; }
  tar -C rootfs -cf "$ROOTTAR.tmp" . && mv "$ROOTTAR.tmp" "$ROOTTAR"
else
  mkdir rootfs && tar -C rootfs -xf "$ROOTTAR"
fi
R=rootfs; S=k/lib/modules/$KVER; D=$R/lib/modules/$KVER
rm -rf "$D"; mkdir -p "$D"
for p in kernel/drivers/xen kernel/net/9p kernel/fs/9p kernel/fs/netfs kernel/fs/fscache kernel/drivers/virtio \
         kernel/drivers/net/virtio_net.ko kernel/drivers/net/net_failover.ko kernel/net/core/failover.ko; do
  mkdir -p "$D/$(dirname $p)"; cp -a "$S/$p" "$D/$(dirname $p)/"
done
cp "$S"/modules.builtin* "$S/modules.order" "$D/"
chroot $R depmod "$KVER"
rm -rf $R/usr/share/doc/* $R/usr/share/man/* $R/usr/share/locale/* $R/usr/share/info/* $R/var/lib/apt/lists/* \
       $R/var/cache/apt/*.bin $R/var/cache/apt/archives/*.deb $R/usr/lib/udev/hwdb.bin $R/usr/lib/udev/hwdb.d
mkdir -p $R/usr/local/bin $R/mnt/host $R/var/lib/xen/guest $R/var/log/xen
install -m 0755 "$HERE/xcmd.py" $R/usr/local/bin/xcmd.py
install -m 0755 "$HERE/dom0-init.sh" $R/init

# 3. guest: the same kernel + a busybox initramfs that burns CPU on a schedule
mkdir -p guest/bin guest/proc guest/sys guest/dev && cp /bin/busybox guest/bin/
install -m 0755 "$HERE/guest-init.sh" guest/init
(cd guest && find . | cpio -o -H newc 2>/dev/null | gzip -9) > $R/var/lib/xen/guest/initrd.gz
cp vmlinuz $R/var/lib/xen/guest/vmlinuz

# 4. Dom0 as an uncompressed initramfs (fastest to unpack under TCG)
(cd $R && find . | cpio -o -H newc 2>/dev/null) > dom0.cpio

# 5. viresad's dependencies for Dom0's Python 3.11, unpacked (no pip, no network in Dom0)
mkdir -p wheels pylib
$PY -m pip download -q --only-binary=:all: --python-version 3.11 --implementation cp --abi cp311 \
    --platform manylinux2014_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux_2_28_x86_64 \
    -d wheels $WHEELS
for w in wheels/*.whl; do $PY -c 'import sys, zipfile; zipfile.ZipFile(sys.argv[1]).extractall(sys.argv[2])' "$w" pylib; done
# byte-compile here when this Python is a 3.11 like Dom0's: importing numpy from 9p under TCG
# otherwise spends most of a minute compiling
if $PY -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then $PY -m compileall -q -j 0 pylib >/dev/null; fi

rm -rf x k rootfs guest ./*.deb
echo "$VERS" > versions.txt; ls wheels > wheels.txt; rm -rf wheels
touch .done; cd "$CACHE"; rm -rf "$OUT"; mv "$OUT.tmp" "$OUT"
ls -la "$OUT" >&2
echo "$OUT"
