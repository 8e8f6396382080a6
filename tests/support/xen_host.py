"""The mock Xen host the daemon-process tests and the reliability benchmark run against.

One state for the mock xl/xentop (tests/support/mock_xen/mockxen.py documents its schema),
the daemon's configuration for it, and the invariants every cap call must keep.
"""

from __future__ import annotations

from pathlib import Path

import yaml

from support.daemon_proc import DaemonProcess
from support.mock_xen import mockxen
from support.paths import MOCK_XEN

WEB = "web 1"  # a name with a space
EVIL = "evil $(touch PWNED); 'q' \"x\" ĸ"  # a shell would run it
LONG = "db;rm -rf ~;" + "x" * 60  # 72 characters
EXCLUDED = "backup"
EVIL_CAP_AT_START = 70  # put back by on_exit: restore
A_MIN, A_MAX = 20, 100  # the controller bounds of config_text()
CONTROLLED_DOMIDS = frozenset({3, 4, 6})  # never 0 (Domain-0), 5 (excluded) or 9 (no name)


def host_state(tmp: Path) -> dict:
    """Two pools (credit2 and credit), Domain-0, three controllable guests, an excluded one
    and one without a name; the xl call log under `tmp`."""
    return {
        "pools": {"Pool-0": {"sched": "credit2", "cpus": 4}, "old": {"sched": "credit", "cpus": 2}},
        "calls_log": str(tmp / "calls.jsonl"),
        "xentop": {"delay_s": 0.25},
        "domains": [
            {"name": "Domain-0", "domid": 0, "vcpus": 2, "demand_pct": 30},
            {"name": WEB, "domid": 3, "vcpus": 1, "demand_pct": 40, "cpu_seconds": 10},
            {
                "name": EVIL,
                "domid": 4,
                "vcpus": 1,
                "demand_pct": 20,
                "pool": "old",
                "cap": EVIL_CAP_AT_START,
            },
            {"name": EXCLUDED, "domid": 5, "vcpus": 1, "demand_pct": 50},
            {"name": LONG, "domid": 6, "vcpus": 2, "demand_pct": 25},
            {"name": None, "domid": 9, "demand_pct": 5},
        ],
    }


def config_text(timeout_s: float = 5.0, **settings: object) -> str:
    """The daemon's configuration for the mock host; `settings` replace top-level keys."""
    doc: dict[str, object] = {
        "backend": "xen",
        "xen": {
            "xl": str(MOCK_XEN / "xl"),
            "xentop": str(MOCK_XEN / "xentop"),
            "timeout_s": timeout_s,
        },
        "sample_period": 1,
        "interval": 1,
        # guard off: these tests pin the paper's cap arithmetic on the mock's flat usage
        "controller": {
            "filter": "last",
            "c": 0.8,
            "a_min": A_MIN,
            "a_max": A_MAX,
            "guard": "off",
        },
        "exclude": [EXCLUDED],
        "min_cap_change": 3,
        "metrics": {"listen": "127.0.0.1:0"},
        # Tests that keep state pass their own file; the others must not share the default.
        "state_file": "",
    }
    doc.update(settings)
    return yaml.safe_dump(doc, sort_keys=False, allow_unicode=True)


def check_calls(calls_log: str) -> list[str]:
    """Invariants over every cap call the daemon made: the exact argv shape, controllable
    domids only, caps within the controller's bounds."""
    bad = []
    for argv in mockxen.sched_set_calls(calls_log):
        shape = (
            len(argv) == 6
            and argv[1] in ("sched-credit", "sched-credit2")
            and argv[2] == "-d"
            and argv[4] == "-c"
        )
        if not shape or not argv[3].isdigit() or not argv[5].isdigit():
            bad.append(f"malformed call {argv}")
            continue
        domid, cap = int(argv[3]), int(argv[5])
        if domid not in CONTROLLED_DOMIDS:
            bad.append(f"cap written to domid {domid}: {argv}")
        if not A_MIN <= cap <= A_MAX:
            bad.append(f"cap {cap} outside [{A_MIN}, {A_MAX}]: {argv}")
    return bad


class MockXenHost:
    """host_state() in a state file under `tmp`: edit `state`, then `write()`; the mocks
    re-read it on every call."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.path = tmp / "state.json"
        self.state = host_state(tmp)
        self.write()

    @property
    def env(self) -> dict[str, str]:
        """What a process running the mocks needs in its environment."""
        return {mockxen.STATE_ENV: str(self.path)}

    @property
    def calls_log(self) -> str:
        return self.state["calls_log"]

    def write(self) -> None:
        mockxen.write_state(str(self.path), self.state)

    def domain(self, name: str | None) -> dict:
        return next(d for d in self.state["domains"] if d["name"] == name)

    def set_calls(self) -> list[list[str]]:
        """argv of every `xl sched-credit[2] -d D -c C` call so far."""
        return mockxen.sched_set_calls(self.calls_log)

    def write_config(self, text: str) -> Path:
        path = self.tmp / "host.yaml"
        path.write_text(text)
        return path

    def daemon(self, text: str) -> DaemonProcess:
        """The real daemon process on this host with configuration `text`."""
        return DaemonProcess(self.write_config(text), env=self.env)
