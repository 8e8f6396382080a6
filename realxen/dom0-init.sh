#!/bin/sh
# PID 1 of Dom0 (no systemd): what xencommons does, then the 9p share and the command server.
export PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
mount -t proc proc /proc; mount -t sysfs sysfs /sys; mount -t devtmpfs devtmpfs /dev
mkdir -p /dev/pts /dev/shm; mount -t devpts devpts /dev/pts; mount -t tmpfs tmpfs /run; mount -t tmpfs tmpfs /tmp
hostname dom0
echo "DOM0-INIT uptime $(cut -d' ' -f1 /proc/uptime)"
for m in xenfs xen-evtchn xen-gntdev xen-gntalloc xen-privcmd; do modprobe $m || echo "modprobe $m failed"; done
mount -t xenfs xenfs /proc/xen || echo "xenfs mount failed"
mkdir -p /run/lock /run/xen /run/xenstored /var/log/xen /var/lib/xen
export XENSTORED_ROOTDIR=/run/xenstored
/usr/lib/xen-4.17/bin/xenstored --pid-file /run/xenstore.pid || echo "xenstored failed"
i=0; while ! xenstore-read -s / >/dev/null 2>&1 && [ $i -lt 50 ]; do sleep 0.2; i=$((i+1)); done
/usr/lib/xen-4.17/bin/xen-init-dom0 || echo "xen-init-dom0 failed"
/usr/lib/xen-4.17/bin/xenconsoled --pid-file /run/xenconsoled.pid || echo "xenconsoled failed"
ip link set lo up
modprobe virtio_pci; sleep 0.5
if modprobe virtio_net && [ -e /sys/class/net/eth0 ]; then
  ip link set eth0 up; ip addr add 10.0.2.15/24 dev eth0; ip route add default via 10.0.2.2
fi
modprobe 9pnet_virtio; modprobe 9p
mount -t 9p -o trans=virtio,version=9p2000.L,msize=262144 host0 /mnt/host && echo "9p share mounted on /mnt/host"
python3 /usr/local/bin/xcmd.py >/var/log/xcmd.log 2>&1 &
echo "DOM0-READY uptime $(cut -d' ' -f1 /proc/uptime)"
while true; do setsid sh -c 'exec sh -i </dev/hvc0 >/dev/hvc0 2>&1'; sleep 1; done
