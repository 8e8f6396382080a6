#!/bin/busybox sh
# PID 1 of a test guest: burns CPU on a schedule read from the kernel command line.
#   duty=PCT                     demand from the start (default 100), work-conserving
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
# Work-conserving demand: the schedule owes D % of a CPU per unit of wall time; one busy
# process runs while the CPU it has had (utime + stime, USER_HZ = 100) is behind what is
# owed, and is paused once it has caught up. Under a cap the debt carries over, as a request
# queue does, bounded at MAXDEBT (5 s of work). Units of OWED/DONE: 1/100 of a tick.
MAXDEBT=50000
yes >/dev/null & P=$!
kill -STOP $P; RUN=0
cs() { read U _ </proc/uptime; NOW=$(( ${U%.*} * 100 + 1${U#*.} - 100 )); }  # no octal
cs; LAST=$NOW; OWED=0
while :; do
  cs
  if [ -n "$SCHED" ]; then
    E=$(( NOW / 100 + OFF ))
    set -- $SCHED
    while [ $# -gt 0 ] && [ "$E" -ge "${1#*@}" ]; do D=${1%@*}; shift; echo "GUEST duty $D% at $E s"; done
    SCHED="$*"
  fi
  OWED=$(( OWED + D * (NOW - LAST) )); LAST=$NOW
  read -r ST </proc/$P/stat; set -- $ST; DONE=$(( (${14} + ${15}) * 100 ))
  [ $(( OWED - DONE )) -gt $MAXDEBT ] && OWED=$(( DONE + MAXDEBT ))
  if [ $OWED -gt $DONE ]; then
    [ $RUN = 1 ] || { kill -CONT $P; RUN=1; }
  else
    [ $RUN = 0 ] || { kill -STOP $P; RUN=0; }
  fi
  usleep 100000
done
