"""A fake cgroup mount under a temporary directory, for tests of the cgroup backend.

The files the kernel shows (v1: split cpu/ and cpuacct/, or combined cpu,cpuacct/; v2:
unified), written by hand: counters only move when a test says so.
"""

from __future__ import annotations

import shutil
from pathlib import Path


class Tree:
    """A fake cgroup mount: v1 (split cpu/ and cpuacct/, or combined cpu,cpuacct/) or v2."""

    def __init__(self, root: Path, version: int, combined: bool = False) -> None:
        self.root = root
        self.version = version
        if version == 2:
            self.cpu = self.acct = root
            self._put(root / "cgroup.controllers", "cpuset cpu io memory pids")
            self._put(root / "cgroup.subtree_control", "")
        else:
            self.cpu = root / ("cpu,cpuacct" if combined else "cpu")
            self.acct = self.cpu if combined else root / "cpuacct"
            self._put(self.cpu / "cpu.cfs_quota_us", "-1")
            self._put(self.acct / "cpuacct.usage", "123456789")

    @staticmethod
    def _put(path: Path, text: str) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text + "\n")

    def add(self, rel: str, usage_ns: int = 0, quota_us: int = -1, period_us: int = 100_000):
        if self.version == 2:
            q = "max" if quota_us < 0 else str(quota_us)
            self._put(self.cpu / rel / "cpu.max", f"{q} {period_us}")
            self._put(self.cpu / rel / "cgroup.procs", "")
        else:
            self._put(self.cpu / rel / "cpu.cfs_quota_us", str(quota_us))
            self._put(self.cpu / rel / "cpu.cfs_period_us", str(period_us))
            self._put(self.cpu / rel / "cgroup.procs", "")
            self._put(self.acct / rel / "cgroup.procs", "")
        self.usage(rel, usage_ns)

    def usage(self, rel: str, ns: int, periods: int = 0, throttled: int = 0, t_ns: int = 0):
        if self.version == 2:
            self._put(
                self.cpu / rel / "cpu.stat",
                f"usage_usec {ns // 1000}\nuser_usec {ns // 2000}\nsystem_usec {ns // 2000}\n"
                f"nr_periods {periods}\nnr_throttled {throttled}\n"
                f"throttled_usec {t_ns // 1000}\nnr_bursts 0\nburst_usec 0",
            )
        else:
            self._put(self.acct / rel / "cpuacct.usage", str(ns))
            self._put(
                self.cpu / rel / "cpu.stat",
                f"nr_periods {periods}\nnr_throttled {throttled}\nthrottled_time {t_ns}\n"
                "nr_bursts 0\nburst_time 0",
            )

    def remove(self, rel: str) -> None:
        for mount in {self.cpu, self.acct}:
            shutil.rmtree(mount / rel)

    def quota_file(self, rel: str) -> str:
        name = "cpu.max" if self.version == 2 else "cpu.cfs_quota_us"
        return (self.cpu / rel / name).read_text()
