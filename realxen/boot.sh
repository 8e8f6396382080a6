#!/bin/sh
# Boot Xen 4.17 + Dom0 under QEMU TCG (the KVM here cannot run Xen; see realxen/README.md).
# Usage: boot.sh IMGDIR RUNDIR [extra Xen command line, e.g. sched=credit]
#   IMGDIR  the folder realxen/build.sh printed
#   RUNDIR  per-boot folder: RUNDIR/share is Dom0's /mnt/host (9p); qemu.pid, serial.log,
#           serial.sock and mon.sock are written here
# Env: QEMU_CPU (default max,-smap,-xsave: see README), PORT host port (127.0.0.1 only) of Dom0's command server (default 18000),
#      QEMU_MEM MiB (default 2048), DOM0_MEM (default 768M), BOOT_TIMEOUT s (default 180)
# Exit 0 once Dom0's command server answers; otherwise 1 (QEMU is killed).
set -u
IMG=$1; RUN=$2; shift 2
PORT=${PORT:-18000}
mkdir -p "$RUN/share"
rm -f "$RUN/serial.log" "$RUN/qemu.pid" "$RUN/serial.sock" "$RUN/mon.sock"
up() { python3 -c 'import sys, urllib.request; urllib.request.urlopen(sys.argv[1], timeout=1)' \
       "http://127.0.0.1:$PORT/" >/dev/null 2>&1; }
if up; then echo "port $PORT already answers: another Dom0 is running" >&2; exit 1; fi
start=$(date +%s)
qemu-system-x86_64 -accel tcg,thread=multi -cpu "${QEMU_CPU:-max,-smap,-xsave}" -m "${QEMU_MEM:-2048}" -smp 2 \
  -display none -no-reboot \
  -chardev "socket,id=s0,path=$RUN/serial.sock,server=on,wait=off,logfile=$RUN/serial.log" -serial chardev:s0 \
  -monitor "unix:$RUN/mon.sock,server,nowait" \
  -netdev "user,id=n0,hostfwd=tcp:127.0.0.1:$PORT-:8000" -device virtio-net-pci,netdev=n0 \
  -virtfs "local,path=$RUN/share,mount_tag=host0,security_model=none,id=fs0" \
  -kernel "$IMG/xen.elf" \
  -append "dom0_mem=${DOM0_MEM:-768M},max:${DOM0_MEM:-768M} dom0_max_vcpus=2 console=com1 com1=115200 loglvl=all guest_loglvl=all noreboot $*" \
  -initrd "$IMG/vmlinuz console=hvc0 earlyprintk=xen,$IMG/dom0.cpio" \
  -pidfile "$RUN/qemu.pid" -daemonize || exit 1
deadline=$((start + ${BOOT_TIMEOUT:-180}))
while [ "$(date +%s)" -lt $deadline ]; do
  if up; then echo "qemu pid $(cat "$RUN/qemu.pid"); Dom0 answers after $(( $(date +%s) - start )) s"; exit 0; fi
  kill -0 "$(cat "$RUN/qemu.pid" 2>/dev/null)" 2>/dev/null || { echo "QEMU died; see $RUN/serial.log" >&2; exit 1; }
  sleep 0.5
done
echo "Dom0 did not answer within ${BOOT_TIMEOUT:-180} s; see $RUN/serial.log" >&2
kill "$(cat "$RUN/qemu.pid")" 2>/dev/null
exit 1
