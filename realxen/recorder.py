#!/usr/bin/env python3
"""Runs in Dom0 (standard library only): the hypervisor's view, once a second, as JSON lines.

    recorder.py OUT.jsonl [xl-sched-command]

Each line: {"t": unix time, "cpu": {name: CPU(%) from `xentop -b -d 1`},
            "caps": {name: cap from `xl sched-credit2` (or the command given)},
            "caps_t": unix time of that listing}.
"t" is when xentop began printing that frame. The caps are listed every CAPS_EVERY_S after
a frame arrives, and each row carries the newest listing: a listing per second cost Dom0
about 0.65 of a CPU under TCG (2026-12-24), and the daemon changes a cap once per 5-s
interval. xentop's first frame (all 0.0) is skipped; a dead xentop is restarted.

A thread reads xentop and keeps only its newest frame. On a loaded Dom0 one `xl` listing can
take longer than xentop's period: read in line with the listings, frames queued in the pipe
and were stamped minutes after xentop printed them (seen on 2026-12-24: a destroyed guest
still in the rows 2.6 minutes later).
"""

import contextlib
import json
import subprocess
import sys
import threading
import time

CAPS_EVERY_S = 5.0


def parse_caps(text: str) -> dict[str, int]:
    """`xl sched-credit[2]` (all pools or -d DOM) -> {name: cap}."""
    caps = {}
    for line in text.splitlines():
        f = line.split()
        if len(f) >= 4 and f[-3].isdigit() and f[-2].isdigit() and f[-1].lstrip("-").isdigit():
            caps[" ".join(f[:-3])] = int(f[-1])
    return caps


def frames(argv):
    """Yield (t, {name: cpu%}) per xentop frame, from the second frame of each child on;
    t is when the frame's header line was read (xentop prints a frame whole)."""
    while True:
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        frame, t, n = None, 0.0, 0
        try:
            for line in proc.stdout:
                f = line.split()
                if not f:
                    continue
                if f[0] == "NAME":
                    if frame is not None and n > 1:
                        yield t, frame
                    frame, t, n = {}, time.time(), n + 1
                elif frame is not None and len(f) >= 4:
                    with contextlib.suppress(ValueError):
                        frame[f[0]] = float(f[3])
        finally:  # the generator closed: no xentop left behind
            if proc.poll() is None:
                proc.kill()
            proc.wait()
            proc.stdout.close()
        time.sleep(0.5)


class Newest:
    """The newest xentop frame, filled by a reader thread."""

    def __init__(self, argv):
        self._cond = threading.Condition()
        self._frame = None
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._read, args=(argv,), daemon=True)
        self._thread.start()

    def _read(self, argv):
        gen = frames(argv)
        for item in gen:
            if self._closed.is_set():
                break
            with self._cond:
                self._frame = item
                self._cond.notify()
        gen.close()

    def close(self, timeout_s=5.0):
        """Stop reading and kill xentop (at its next frame)."""
        self._closed.set()
        self._thread.join(timeout_s)

    def next_after(self, t):
        """The newest frame stamped after t (waits for one)."""
        with self._cond:
            self._cond.wait_for(lambda: self._frame is not None and self._frame[0] > t)
            return self._frame


def list_caps(sched):
    """{name: cap} from `xl SCHED`, None when xl fails or hangs (a loaded Dom0)."""
    try:
        p = subprocess.run(["/usr/sbin/xl", sched], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return parse_caps(p.stdout) if p.returncode == 0 else None


def record(fh, newest, caps_of, caps_every_s, rows=None):
    """Write a row per new frame (`rows` of them, forever when None); `caps_of()` is called
    once `caps_every_s` has passed since the last listing, and a failed one keeps the last."""
    last_t, caps, caps_t = 0.0, None, 0.0
    while rows is None or rows > 0:
        last_t, frame = newest.next_after(last_t)
        if time.time() - caps_t >= caps_every_s:
            listed = caps_of()
            if listed is not None:
                caps, caps_t = listed, time.time()
        row = {"t": round(last_t, 2), "cpu": frame}
        if caps is not None:
            row["caps"], row["caps_t"] = caps, round(caps_t, 2)
        fh.write(json.dumps(row) + "\n")
        rows = None if rows is None else rows - 1


def main():
    out = sys.argv[1]
    sched = sys.argv[2] if len(sys.argv) > 2 else "sched-credit2"
    newest = Newest(["/usr/sbin/xentop", "-b", "-d", "1"])
    with open(out, "a", buffering=1) as fh:
        record(fh, newest, lambda: list_caps(sched), CAPS_EVERY_S)


if __name__ == "__main__":
    main()
