#!/usr/bin/env python3
"""Runs in Dom0 (standard library only): the hypervisor's view, once a second, as JSON lines.

    recorder.py OUT.jsonl [xl-sched-command]

Each line: {"t": unix time, "cpu": {name: CPU(%) from `xentop -b -d 1`},
            "caps": {name: cap from `xl sched-credit2` (or the command given)}}.
xentop's first frame (all 0.0) is skipped; a dead xentop is restarted.
"""

import contextlib
import json
import subprocess
import sys
import time


def parse_caps(text: str) -> dict[str, int]:
    """`xl sched-credit[2]` (all pools or -d DOM) -> {name: cap}."""
    caps = {}
    for line in text.splitlines():
        f = line.split()
        if len(f) >= 4 and f[-3].isdigit() and f[-2].isdigit() and f[-1].lstrip("-").isdigit():
            caps[" ".join(f[:-3])] = int(f[-1])
    return caps


def frames(argv):
    """Yield {name: cpu%} per xentop frame, from the second frame of each child on."""
    while True:
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        frame, n = None, 0
        for line in proc.stdout:
            f = line.split()
            if not f:
                continue
            if f[0] == "NAME":
                if frame is not None and n > 1:
                    yield frame
                frame, n = {}, n + 1
            elif frame is not None and len(f) >= 4:
                with contextlib.suppress(ValueError):
                    frame[f[0]] = float(f[3])
        proc.wait()
        time.sleep(0.5)


def main():
    out, sched = sys.argv[1], (sys.argv[2] if len(sys.argv) > 2 else "sched-credit2")
    with open(out, "a", buffering=1) as fh:
        for frame in frames(["/usr/sbin/xentop", "-b", "-d", "1"]):
            now = time.time()
            try:
                p = subprocess.run(
                    ["/usr/sbin/xl", sched], capture_output=True, text=True, timeout=20
                )
                caps = parse_caps(p.stdout)
            except (OSError, subprocess.TimeoutExpired):
                caps = None  # a loaded Dom0: keep the CPU sample, no caps this time
            row = {"t": round(now, 2), "cpu": frame}
            if caps is not None:
                row["caps"] = caps
            fh.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
