#!/bin/busybox sh
# PID 1 of a test guest: burns CPU on a schedule read from the kernel command line.
#   duty=PCT                     demand from the start (default 100), period 500 ms
#   at=PCT@SEC[,PCT@SEC...]      switch to PCT at SEC seconds (ascending)
#   step=PCT@SEC                 the same, one switch
#   t0=EPOCH                     SEC counts from this Unix time (Xen's wallclock) instead of
#                                the guest's boot: several guests then share one time base
/bin/busybox --install -s /bin
mount -t proc proc /proc; mount -t sysfs sys /sys; mount -t devtmpfs dev /dev
arg() { sed -n "s/.*[ ]$1=\([0-9@,]*\).*/\1/p" /proc/cmdline; }
D=$(arg duty); [ -n "$D" ] || D=100
SCHED=$(arg at); [ -n "$SCHED" ] || SCHED=$(arg step)
T0=$(arg t0)
read U _ </proc/uptime; U=${U%.*}
OFF=0; [ -n "$T0" ] && OFF=$(( $(date +%s) - U - T0 ))   # elapsed = uptime + OFF
echo "GUEST UP: duty $D% at '$SCHED' t0 '$T0' offset $OFF; cmdline: $(cat /proc/cmdline)"
SCHED=$(echo "$SCHED" | tr ',' ' ')
# one busy process, paused and resumed: no process start per period
yes >/dev/null & P=$!
while :; do
  if [ -n "$SCHED" ]; then
    read U _ </proc/uptime; E=$(( ${U%.*} + OFF ))
    set -- $SCHED
    while [ $# -gt 0 ] && [ "$E" -ge "${1#*@}" ]; do D=${1%@*}; shift; echo "GUEST duty $D% at $E s"; done
    SCHED="$*"
  fi
  if [ "$D" -ge 100 ]; then kill -CONT $P; sleep 1; continue; fi
  if [ "$D" -le 0 ]; then kill -STOP $P; sleep 1; continue; fi
  kill -CONT $P; usleep $((D * 5000)); kill -STOP $P; usleep $(((100 - D) * 5000))
done
