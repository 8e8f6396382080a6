"""XenBackend against the mock xl/xentop (tests/mock_xen), driven by a temporary state file."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from support.mock_xen import mockxen
from support.paths import DATA, MOCK_XEN, TESTS

from viresad.backends.base import Backend, BackendError, DomainRef, Frame, HostCpus
from viresad.backends.xen import XenBackend
from viresad.backends.xen_tools import XenParseError, parse_xl_info_cpus

HERE = TESTS
MOCK_DIR = MOCK_XEN
XEN_DATA = DATA / "xen"
XL = str(MOCK_DIR / "xl")
XENTOP = str(MOCK_DIR / "xentop")
EVIL = "evil $(reboot); 'x' \"y\" домен"
WEB = "web 1"
DOM0 = DomainRef("Domain-0", 0)
WEB_REF = DomainRef(WEB, 3)
EVIL_REF = DomainRef(EVIL, 4)


class Host:
    """The mock host: a state file the mocks re-read, and the log of `xl` calls."""

    def __init__(self, tmp_path: Path) -> None:
        self.path = str(tmp_path / "state.json")
        self.calls_path = str(tmp_path / "calls.jsonl")
        self.state: dict = {
            "pools": {
                "Pool-0": {"sched": "credit2", "cpus": 8},
                "legacy": {"sched": "credit", "cpus": 2},
            },
            "calls_log": self.calls_path,
            "xentop": {"delay_s": 0.15},
            "domains": [
                {"name": "Domain-0", "domid": 0, "vcpus": 2, "demand_pct": 10},
                {
                    "name": WEB,
                    "domid": 3,
                    "vcpus": 2,
                    "max_vcpus": 4,
                    "demand_pct": 50,
                    "cpu_seconds": 100,
                },
                {"name": EVIL, "domid": 4, "vcpus": 1, "demand_pct": 30, "pool": "legacy"},
                {"name": None, "domid": 9, "demand_pct": 5},
            ],
        }
        self.write()

    def write(self) -> None:
        mockxen.write_state(self.path, self.state)

    def domain(self, name: str | None) -> dict:
        return next(d for d in self.state["domains"] if d["name"] == name)

    def fault(self, key: str, **fault: object) -> None:
        self.state.setdefault("faults", {})[key] = fault
        self.write()

    def calls(self) -> list[list[str]]:
        return [c["argv"] for c in mockxen.read_calls(self.calls_path)]

    def sched_sets(self) -> list[list[str]]:
        return mockxen.sched_set_calls(self.calls_path)

    def cap(self, domid: int) -> int:
        state = mockxen.read_state(self.path)
        return next(d.get("cap", 0) for d in state["domains"] if d["domid"] == domid)


@pytest.fixture
def host(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Host:
    monkeypatch.setenv(mockxen.STATE_ENV, str(tmp_path / "state.json"))
    return Host(tmp_path)


@pytest.fixture
def make(host: Host) -> Iterator[Callable[..., XenBackend]]:
    made: list[XenBackend] = []

    def factory(start: bool = True, **kwargs: object) -> XenBackend:
        backend = XenBackend(XL, XENTOP, **kwargs)  # type: ignore[arg-type]
        made.append(backend)
        if start:
            backend.start()
        return backend

    yield factory
    for backend in made:
        backend.close()


def collect(
    backend: XenBackend,
    until: Callable[[list[Frame]], bool],
    timeout_s: float = 30.0,  # xentop restarts back off: generous for a loaded machine
    frames: list[Frame] | None = None,
) -> list[Frame]:
    frames = [] if frames is None else frames
    deadline = time.monotonic() + timeout_s
    while not until(frames):
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out; {len(frames)} frames: {frames[-3:]}")
        time.sleep(0.05)
        frames.extend(backend.poll().frames)
    return frames


def usage(frame: Frame) -> dict[DomainRef, float]:
    return dict(frame.usage_pct)


def refs(frames: list[Frame]) -> set[DomainRef]:
    return {ref for f in frames for ref, _ in f.usage_pct}


def kinds(errors: list[BackendError]) -> set[tuple[str, str]]:
    return {(e.operation, e.kind) for e in errors}


def test_protocol_and_constructor_checks(host: Host) -> None:
    backend: Backend = XenBackend(XL, XENTOP)
    assert backend.name == "xen"
    with pytest.raises(ValueError, match="absolute"):
        XenBackend("xl", XENTOP)
    with pytest.raises(ValueError, match="absolute"):
        XenBackend(XL, "./xentop")
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError):
            XenBackend(XL, XENTOP, sample_period_s=bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        XenBackend(XL, XENTOP, timeout_s=0)


def test_frames_arrive_first_frame_dropped_domids_mapped(host: Host, make) -> None:
    backend = make()
    poll = backend.poll()
    assert {d.ref for d in poll.domains} == {DOM0, WEB_REF, EVIL_REF}  # no (null) domain
    assert {d.ref: d.max_vcpus for d in poll.domains}[WEB_REF] == 4
    frames = collect(backend, lambda fs: len(fs) >= 3)
    assert refs(frames) == {DOM0, WEB_REF, EVIL_REF}
    for frame in frames:  # xentop's first frame (all 0.0) never comes through
        assert usage(frame) == pytest.approx({DOM0: 10.0, WEB_REF: 50.0, EVIL_REF: 30.0}, abs=0.2)
    times = [f.time_s for f in frames]
    assert times == sorted(times) and times[-1] <= time.monotonic()
    stats = backend.stats()
    assert stats["first_frames_dropped"] == 1 and stats["xentop_spawns"] == 1
    assert backend.drain_errors() == []
    argv = ["xl", "list", "-c"]
    assert host.calls()[:2] == [argv, ["xl", "cpupool-list"]]


def test_reboot_gives_new_ref_and_vanished_domain_disappears(host: Host, make) -> None:
    backend = make()
    frames = collect(backend, lambda fs: WEB_REF in refs(fs))
    host.domain(WEB).update(domid=12, cpu_seconds=0)  # same name, new instance
    host.state["domains"].remove(host.domain(EVIL))
    host.write()
    new_web = DomainRef(WEB, 12)
    mark = len(frames)
    collect(backend, lambda fs: new_web in refs(fs[mark:]) and len(fs) > mark + 2, frames=frames)
    seen = [ref.domid for f in frames for ref, _ in f.usage_pct if ref.name == WEB]
    assert seen == sorted(seen) and seen[-1] == 12  # never the old domid after the new one
    assert all(pct > 40 for f in frames for ref, pct in f.usage_pct if ref == new_web)
    domains = {d.ref for d in backend.poll().domains}
    assert domains == {DOM0, new_web}
    tail = frames[-2:]
    assert EVIL_REF not in refs(tail) and WEB_REF not in refs(tail)
    assert backend.drain_errors() == []


def test_xentop_death_is_recovered(host: Host, make) -> None:
    host.fault("xentop", die_after_frames=3, exit_code=1)
    backend = make()
    collect(backend, lambda fs: backend.stats().get("xentop_restarts", 0) >= 2 and len(fs) >= 4)
    errors = backend.drain_errors()
    assert ("sample", "exit_status") in kinds(errors)
    death = next(e for e in errors if e.kind == "exit_status")
    assert death.exit_code == 1 and "libxenstat" in death.stderr
    assert death.command == (XENTOP, "-b", "-f", "-d", "1")
    # each child's first frame is dropped again: every reported value is a real delta
    assert backend.stats()["first_frames_dropped"] >= 2


def test_xentop_stall_is_recovered(host: Host, make) -> None:
    host.fault("xentop", stall_after_frames=2, stall_s=60)
    backend = make()
    backend.STALL_PERIODS = 0.8  # 0.8 s at -d 1 (3 periods in production)
    old = backend._sampler
    assert old is not None
    collect(backend, lambda fs: backend.stats().get("xentop_restarts", 0) >= 1 and len(fs) >= 2)
    assert ("sample", "timeout") in kinds(backend.drain_errors())
    assert old.proc.poll() is not None  # the stalled child was killed


def test_set_cap_exact_argv_on_credit_and_credit2(host: Host, make) -> None:
    backend = make()
    backend.set_cap(WEB_REF, 250)
    backend.set_cap(EVIL_REF, 60)
    assert host.sched_sets() == [
        ["xl", "sched-credit2", "-d", "3", "-c", "250"],
        ["xl", "sched-credit", "-d", "4", "-c", "60"],
    ]
    assert (host.cap(3), host.cap(4)) == (250, 60)
    assert backend.read_caps() == {DOM0: 0, WEB_REF: 250, EVIL_REF: 60}
    assert host.calls()[-2:] == [["xl", "sched-credit"], ["xl", "sched-credit2"]]


def test_read_caps_lists_only_the_schedulers_the_pools_run(host: Host, make) -> None:
    host.state["pools"] = {"Pool-0": {"sched": "credit2", "cpus": 8}}
    host.domain(EVIL)["pool"] = "Pool-0"
    host.write()
    backend = make()
    before = len(host.calls())
    assert backend.read_caps() == {DOM0: 0, WEB_REF: 0, EVIL_REF: 0}
    assert host.calls()[before:] == [["xl", "sched-credit2"]]
    # a pool of the other scheduler appears: the mapping refresh finds it (unknown pool),
    # and the next read lists both
    host.state["pools"]["legacy"] = {"sched": "credit", "cpus": 2}
    host.domain(EVIL)["pool"] = "legacy"
    host.write()
    backend._refresh_mapping()
    before = len(host.calls())
    backend.read_caps()
    assert host.calls()[before:] == [["xl", "sched-credit"], ["xl", "sched-credit2"]]


def test_wrong_scheduler_is_redetected_and_retried_once(host: Host, make) -> None:
    backend = make()
    host.state["pools"]["Pool-0"]["sched"] = "credit"  # the backend still believes credit2
    host.write()
    before = len(host.calls())
    backend.set_cap(WEB_REF, 80)
    assert host.calls()[before:] == [
        ["xl", "sched-credit2", "-d", "3", "-c", "80"],
        ["xl", "cpupool-list"],
        ["xl", "sched-credit", "-d", "3", "-c", "80"],
    ]
    assert host.cap(3) == 80
    backend.set_cap(WEB_REF, 90)  # the pool map was re-detected
    assert host.calls()[-1] == ["xl", "sched-credit", "-d", "3", "-c", "90"]
    assert backend.stats()["wrong_scheduler"] == 1
    # when both commands fail, the second error is raised
    host.fault("sched-credit", exit_code=1, stderr=mockxen.NO_XEN_STDERR, match=["-c"])
    host.state["pools"]["Pool-0"]["sched"] = "credit2"
    host.write()
    with pytest.raises(BackendError) as info:
        backend.set_cap(WEB_REF, 70)
    assert info.value.kind == "exit_status" and "cannot init xl context" in info.value.stderr


def test_set_cap_refusals(host: Host, make) -> None:
    backend = make()
    for bad in (0, True, False, 2.5, "50", None, 401, -5):
        with pytest.raises(ValueError):
            backend.set_cap(WEB_REF, bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        backend.set_cap(EVIL_REF, 101)  # one vCPU
    with pytest.raises(ValueError, match="Domain-0"):
        backend.set_cap(DOM0, 100)
    for ref in (DomainRef("web 2", 3), DomainRef(WEB, 99), DomainRef("(null)", 9)):
        with pytest.raises(BackendError) as info:
            backend.set_cap(ref, 50)
        assert (info.value.operation, info.value.kind) == ("set_cap", "identity")
    backend.set_cap(WEB_REF, 400)  # 100 * max vCPUs is allowed
    assert host.sched_sets() == [["xl", "sched-credit2", "-d", "3", "-c", "400"]]


def test_timeouts_and_exit_status(host: Host, make) -> None:
    backend = make()  # the default timeout: on a busy machine a mock call may take 0.5 s
    default_timeout_s, backend.timeout_s = backend.timeout_s, 1.0  # the hanging call only
    host.fault("sched-credit2", hang_s=60, match=["-c"])
    t0 = time.monotonic()
    with pytest.raises(BackendError) as info:
        backend.set_cap(WEB_REF, 50)
    assert time.monotonic() - t0 < 30  # killed at its timeout, not waited for
    backend.timeout_s = default_timeout_s
    err = info.value
    assert (err.operation, err.kind, err.exit_code) == ("set_cap", "timeout", None)
    assert err.command == (XL, "sched-credit2", "-d", "3", "-c", "50")
    host.fault("sched-credit2", exit_code=1, stderr="libxl_domain_sched_params_set failed.\n")
    with pytest.raises(BackendError) as info:
        backend.set_cap(WEB_REF, 50)
    assert (info.value.kind, info.value.exit_code) == ("exit_status", 1)
    assert "params_set failed" in str(info.value)
    host.fault("sched-credit", garbage=True)
    with pytest.raises(BackendError) as info:
        backend.read_caps()
    assert (info.value.operation, info.value.kind) == ("read_caps", "parse")


def test_start_errors(host: Host, make, tmp_path: Path) -> None:
    missing = str(tmp_path / "nope")
    with pytest.raises(BackendError) as info:
        XenBackend(missing, XENTOP).start()
    assert (info.value.operation, info.value.kind) == ("list", "spawn")
    backend = XenBackend(XL, missing)
    with pytest.raises(BackendError) as info:
        backend.start()
    assert (info.value.operation, info.value.kind) == ("sample", "spawn")
    backend.close()
    host.fault("list", truncate=True)
    with pytest.raises(BackendError) as info:
        make()
    assert info.value.kind == "parse"
    host.fault("list", hang_s=5)
    with pytest.raises(BackendError) as info:
        make(timeout_s=0.3)
    assert info.value.kind == "timeout"


def test_bad_duplicate_and_unknown_rows_and_few_spawns(host: Host, make) -> None:
    host.fault("xentop", unknown_domain="ghost", duplicate_rows=True, bad_row=True)
    backend = make()
    frames = collect(backend, lambda fs: len(fs) >= 5)
    assert refs(frames) == {DOM0, WEB_REF, EVIL_REF}  # "ghost" has no domid: never reported
    stats = backend.stats()
    assert stats["duplicate_rows"] >= 5 * 4 and stats["bad_rows"] >= 5
    assert ("sample", "parse") in kinds(backend.drain_errors())
    # the persistent name mismatch (ghost) costs one refresh, not one per frame
    assert stats["mapping_refreshes"] <= 3
    assert stats["xl_calls"] <= 5


def test_mapping_failures_are_recorded_not_raised(host: Host, make) -> None:
    backend = make()
    collect(backend, lambda fs: len(fs) >= 1)
    host.fault("list", exit_code=1, stderr=mockxen.NO_XEN_STDERR)
    host.state["domains"].remove(host.domain(EVIL))  # triggers a refresh, which fails
    host.write()
    collect(backend, lambda fs: ("list", "exit_status") in kinds(backend.drain_errors()))
    assert EVIL_REF in {d.ref for d in backend.poll().domains}  # the last good mapping


def test_close_is_idempotent_and_stops_the_child(host: Host, make) -> None:
    backend = make()
    sampler = backend._sampler
    assert sampler is not None
    collect(backend, lambda fs: len(fs) >= 1)
    backend.close()
    assert sampler.proc.poll() is not None and not sampler.thread.is_alive()
    backend.close()
    assert backend.poll().frames == ()


def test_remove_cap_writes_zero_only_through_remove_cap(host: Host, make) -> None:
    backend = make()
    backend.set_cap(WEB_REF, 50)
    with pytest.raises(ValueError):
        backend.set_cap(WEB_REF, 0)
    backend.remove_cap(EVIL_REF)
    assert host.sched_sets() == [
        ["xl", "sched-credit2", "-d", "3", "-c", "50"],
        ["xl", "sched-credit", "-d", "4", "-c", "0"],
    ]
    with pytest.raises(ValueError):
        backend.remove_cap(DOM0)


# --- the host's CPUs (`xl info`) -------------------------------------------------------------


def xl_info_calls(host: Host) -> int:
    return sum(1 for argv in host.calls() if argv[1:] == ["info"])


def captured(name: str, command: str) -> str:
    """The output of one `### $ command` block of a capture in tests/data/xen/."""
    text = (XEN_DATA / name).read_text()
    return text.split(f"### $ {command}\n", 1)[1].split("### rc=", 1)[0]


def test_nr_cpus_parsed_from_xl_info() -> None:
    assert parse_xl_info_cpus((XEN_DATA / "xl-info.txt").read_text()) == 2
    grep = 'xl info | grep -E "xen_version|xen_scheduler|nr_cpus|xen_commandline"'
    for name in ("cap-credit.txt", "cap-credit2.txt"):  # the real host's lines
        assert parse_xl_info_cpus(captured(name, grep)) == 2
    # xl info exits 0 when libxl_get_physinfo fails: it prints no physinfo lines at all
    for bad in ("host                   : dom0\nxen_major              : 4\n", ""):
        with pytest.raises(XenParseError, match="no nr_cpus"):
            parse_xl_info_cpus(bad)
    for value in ("0", "-2", "two", "٣"):
        with pytest.raises(XenParseError, match="positive integer"):
            parse_xl_info_cpus(f"nr_cpus                : {value}\n")


def test_host_cpus_read_at_start_not_at_every_poll(host: Host, make) -> None:
    backend = make()
    assert xl_info_calls(host) == 1
    collect(backend, lambda fs: len(fs) >= 2)
    assert backend.poll().host_cpus == 10.0  # Pool-0's 8 and legacy's 2
    assert xl_info_calls(host) == 1


def test_host_cpus_reread_and_failures_counted_never_fatal(
    host: Host, make, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(HostCpus, "EVERY_POLLS", 0)  # read at every poll, retry at the next
    monkeypatch.setattr(HostCpus, "RETRY_POLLS", 0)
    host.fault("info", exit_code=1, stderr=mockxen.NO_XEN_STDERR)
    backend = make()  # the failed read at start does not fail the start
    assert ("host_info", "exit_status") in kinds(backend.drain_errors())
    host.state.pop("faults")
    host.state["free_cpus"] = 2  # CPUs in no cpupool are the host's too
    host.write()
    assert backend.poll().host_cpus == 12.0

    def fails(kind: str, **fault: object) -> None:
        host.fault("info", **fault)
        assert backend.poll().host_cpus is None
        assert ("host_info", kind) in kinds(backend.drain_errors())

    fails("exit_status", exit_code=1, stderr=mockxen.NO_XEN_STDERR)
    physinfo_failed = {"stdout": "host : h\n", "stderr": "libxl_physinfo failed.\n"}
    fails("parse", exit_code=0, **physinfo_failed)  # xl info's exit status is always 0
    backend.timeout_s = 0.5
    fails("timeout", hang_s=5)
    backend.timeout_s = 5.0
    host.state.pop("faults")
    host.write()
    assert backend.poll().host_cpus == 12.0
