"""The libvirt backend's own behaviour, on the stand-in libvirt module (support/fake_libvirt.py):
the usage units, the quota mapping of both cap modes, instance identity (restart, re-define),
error kinds, deadlines, reconnection, and the error when libvirt-python is missing."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np
import pytest
from support import fake_libvirt
from support.fake_libvirt import FakeHost
from support.paths import REPO

from viresad import backends
from viresad.backends.base import BackendError, DomainRef, HostCpus
from viresad.backends.libvirt import (
    MAX_ABANDONED,
    LibvirtBackend,
    LibvirtConfig,
    _quota_pct,
    instance_id,
)
from viresad.caps import CapWriter
from viresad.cli import main
from viresad.clock import ManualClock
from viresad.config import Config, ConfigError, build
from viresad.metrics import ErrorLog, Metrics
from viresad.params import FilterParams

LIVE = fake_libvirt.VIR_DOMAIN_AFFECT_LIVE


class Env:
    """A fake host on a manual clock, and a backend on both."""

    def __init__(self, **section: object) -> None:
        self.clock = ManualClock(100.0)
        self.host = FakeHost(clock=self.clock.now)
        self.lv = fake_libvirt.module(self.host)
        self.section = LibvirtConfig(**{"keepalive_s": 0, **section})

    def backend(self, sample_period_s: float = 1.0) -> LibvirtBackend:
        return LibvirtBackend(self.section, sample_period_s, clock=self.clock.now, libvirt=self.lv)

    def tick(self, backend: LibvirtBackend, seconds: float = 1.0):
        self.clock.advance(seconds)
        return backend.poll()

    def writes(self) -> list[tuple]:
        return [args for name, args in self.host.calls if name == "setSchedulerParametersFlags"]


def ref(poll, name: str) -> DomainRef:
    return next(d.ref for d in poll.domains if d.ref.name == name)


def usage(poll) -> dict[str, float]:
    return {r.name: pct for f in poll.frames for r, pct in f.usage_pct}


# --- usage -----------------------------------------------------------------------------------


def test_usage_is_cpu_time_delta_in_percent_of_one_cpu_and_vcpus_are_current():
    env = Env()
    env.host.run("web", 40)
    env.host.run("db", 150, vcpus=2)
    b = env.backend()
    b.start()
    first = env.tick(b)
    assert usage(first) == pytest.approx({"web": 40.0, "db": 150.0})
    assert {d.ref.name: d.max_vcpus for d in first.domains} == {"web": 1, "db": 2}
    assert first.frames[0].time_s == 101.0 and first.throttling == ()
    env.host.set_demand("web", 80)
    assert usage(env.tick(b, 2.0))["web"] == pytest.approx(80.0)


def test_first_sight_too_short_polls_and_a_new_instance_give_no_sample():
    env = Env()
    env.host.run("web", 50)
    b = env.backend(sample_period_s=1.0)
    b.start()
    assert usage(env.tick(b, 0.1)) == {}  # < a quarter period: the baseline is kept
    assert usage(env.tick(b, 0.9)) == pytest.approx({"web": 50.0})  # over the whole second
    env.host.stop("web")
    env.host.start("web")  # a new instance: counters from 0, first sight again
    assert usage(env.tick(b)) == {}
    assert usage(env.tick(b)) == pytest.approx({"web": 50.0})


def test_stats_call_asks_for_active_domains_cpu_and_vcpus_without_waiting():
    env = Env()
    env.host.run("web", 10)
    env.backend().start()
    (stats, flags) = next(args for name, args in env.host.calls if name == "getAllDomainStats")
    assert stats == fake_libvirt.VIR_DOMAIN_STATS_CPU_TOTAL | fake_libvirt.VIR_DOMAIN_STATS_VCPU
    assert flags == (
        fake_libvirt.VIR_CONNECT_GET_ALL_DOMAINS_STATS_ACTIVE
        | fake_libvirt.VIR_CONNECT_GET_ALL_DOMAINS_STATS_NOWAIT
    )


def test_stopped_domains_leave_the_poll():
    env = Env()
    env.host.run("web", 10)
    env.host.run("db", 10)
    b = env.backend()
    b.start()
    env.host.stop("db")
    assert {d.ref.name for d in env.tick(b).domains} == {"web"}
    assert b.drain_errors() == []  # a shutdown is lifecycle, not an error


# --- caps: the quota mapping -----------------------------------------------------------------


def test_global_mode_writes_global_quota_live_and_caps_the_whole_domain():
    env = Env()
    env.host.run("db", 150, vcpus=2)
    b = env.backend()
    b.start()
    db = ref(env.tick(b), "db")
    b.set_cap(db, 30)
    assert env.writes() == [({"global_period": 100_000, "global_quota": 30_000}, LIVE)]
    assert b.read_caps() == {db: 30}
    assert usage(env.tick(b, 2.0))["db"] == pytest.approx(30.0)  # the model obeys the quota
    b.set_cap(db, 175)
    assert env.host._named("db").sched["global_quota"] == 175_000
    b.remove_cap(db)
    assert env.writes()[-1] == ({"global_period": 100_000, "global_quota": -1}, LIVE)
    assert b.read_caps() == {db: 0}
    assert env.host._named("db").sched["vcpu_quota"] == -1  # the other knob untouched


def test_vcpu_mode_divides_the_cap_over_the_vcpus():
    env = Env(cap_mode="vcpu", period_us=200_000)
    env.host.run("db", 400, vcpus=4)
    b = env.backend()
    b.start()
    db = ref(env.tick(b), "db")
    b.set_cap(db, 200)
    assert env.writes() == [({"vcpu_period": 200_000, "vcpu_quota": 100_000}, LIVE)]
    assert b.read_caps() == {db: 200}
    assert usage(env.tick(b))["db"] == pytest.approx(200.0)  # 4 x 100 ms per 200 ms
    b.set_cap(db, 150)  # 37.5 % of a period per vCPU
    assert env.host._named("db").sched["vcpu_quota"] == 75_000
    b.remove_cap(db)
    assert env.host._named("db").sched["vcpu_quota"] == -1 and b.read_caps() == {db: 0}
    assert env.host._named("db").sched["global_quota"] == -1


def test_a_cap_below_the_kernels_floor_reads_back_as_written_no_rewrite_loop():
    """vcpu mode, 4 vCPUs: cap 1 % is 500 us per vCPU, below the kernel's 1000 us; 1000 us
    is written (2 % in force) and the read-back says 1, what viresad wrote, so the daemon
    does not see a mismatch and write it again at every interval."""
    env = Env(cap_mode="vcpu", period_us=200_000)
    env.host.run("db", 400, vcpus=4)
    b = env.backend()
    b.start()
    db = ref(env.tick(b), "db")
    b.set_cap(db, 1)
    assert env.host._named("db").sched["vcpu_quota"] == 1000
    assert b.read_caps() == {db: 1}
    env.host._named("db").sched["vcpu_quota"] = 2000  # an operator's own value reads as it is
    assert b.read_caps() == {db: 4}
    b.remove_cap(db)
    env.host._named("db").sched["vcpu_quota"] = 1000  # not viresad's write any more
    assert b.read_caps() == {db: 2}


def test_in_global_mode_every_cap_from_1_percent_reads_back_as_written():
    env = Env(period_us=100_000)  # the smallest period: 1 % is the kernel's 1000 us
    env.host.run("db", 400, vcpus=4)
    b = env.backend()
    b.start()
    db = ref(env.tick(b), "db")
    for cap in (1, 2, 3, 99, 101, 399, 400):
        b.set_cap(db, cap)
        assert b.read_caps() == {db: cap}
        # and so it reads in another process too, which knows nothing of the writes
        assert _quota_pct(env.host._named("db").sched["global_quota"], 100_000, 1) == cap


def test_read_caps_reads_what_an_operator_set_and_unlimited_forms():
    env = Env()
    web = env.host.run("web", 50)
    web.sched.update(global_period=200_000, global_quota=180_000)  # set by hand: 90 %
    # cgroup v2's "max", as libvirt reports it: exactly its largest quota
    env.host.run("db", 50).sched["global_quota"] = fake_libvirt.QUOTA_MAX
    env.host.run("big", 50).sched["global_quota"] = 18_446_744_073_709_551  # older: 2**64 // 1000
    env.host.run("lo", 50).sched["global_quota"] = 1  # below libvirt's range: still capped
    b = env.backend()
    b.start()
    poll = b.poll()
    caps = {r.name: c for r, c in b.read_caps().items()}
    assert caps == {"web": 90, "db": 0, "big": 0, "lo": 1}
    assert {r.name for r in b.read_caps()} == {d.ref.name for d in poll.domains}


def test_caps_outside_the_vcpus_or_not_ints_are_refused_before_any_call():
    env = Env()
    env.host.run("web", 50, vcpus=2)
    b = env.backend()
    b.start()
    web = ref(b.poll(), "web")
    for bad in (0, 201, -5):
        with pytest.raises(ValueError):
            b.set_cap(web, bad)
    for bad in (30.0, True, "30"):
        with pytest.raises(ValueError):
            b.set_cap(web, bad)  # type: ignore[arg-type]
    assert env.writes() == []


def test_no_global_quota_is_unsupported_and_vcpu_mode_works_there():
    env = Env()
    env.host.has_global = False  # libvirt < 1.3.3
    env.host.run("web", 50)
    b = env.backend()
    b.start()
    web = ref(b.poll(), "web")
    with pytest.raises(BackendError) as info:
        b.read_caps()
    err = info.value
    assert (err.operation, err.kind) == ("read_caps", "unsupported") and "global_quota" in str(err)
    env2 = Env(cap_mode="vcpu")
    env2.host.has_global = False
    env2.host.run("web", 50)
    b2 = env2.backend()
    b2.start()
    web = ref(b2.poll(), "web")
    b2.set_cap(web, 40)
    assert b2.read_caps() == {web: 40}


# --- identity --------------------------------------------------------------------------------


def test_instance_ids_are_stable_distinct_and_never_dom0():
    u1, u2 = "6f2a1c9e-0d3b-4a77-9a1c-3d1e5b7c9f10", "6f2a1c9e-0d3b-4a77-9a1c-3d1e5b7c9f11"
    assert instance_id(u1, 3) == instance_id(u1.upper(), 3)  # the same in every process
    assert len({instance_id(u1, 3), instance_id(u1, 4), instance_id(u2, 3)}) == 3
    assert all(0 < instance_id(u1, i) < 2**31 for i in range(1, 2000))


def test_restart_and_redefine_are_new_instances_and_stale_refs_write_nothing():
    env = Env()
    env.host.run("web", 50)
    b = env.backend()
    b.start()
    old = ref(b.poll(), "web")
    env.host.stop("web")
    env.host.start("web")  # same UUID, new libvirt ID
    restarted = ref(env.tick(b), "web")
    assert restarted.name == "web" and restarted != old
    env.host.stop("web")
    env.host.undefine("web")
    env.host.run("web", 50)  # defined again: new UUID
    redefined = ref(env.tick(b), "web")
    assert redefined not in (old, restarted)
    for stale in (old, restarted, DomainRef("nope", 1)):
        with pytest.raises(BackendError) as info:
            b.set_cap(stale, 30)
        assert info.value.kind in ("identity", "not_found")
    assert env.writes() == []


def test_a_restart_between_poll_and_write_is_caught_by_the_id_check():
    env = Env()
    env.host.run("web", 50)
    b = env.backend()
    b.start()
    web = ref(b.poll(), "web")
    env.host.stop("web")
    with pytest.raises(BackendError) as info:
        b.set_cap(web, 30)
    assert (info.value.operation, info.value.kind) == ("set_cap", "not_found")
    env.host.start("web")  # running again, another ID, not yet polled
    with pytest.raises(BackendError) as info:
        b.remove_cap(web)
    assert (info.value.operation, info.value.kind) == ("remove_cap", "identity")
    assert env.writes() == []


def test_refs_survive_a_libvirtd_restart_and_the_connection_is_opened_again():
    env = Env()
    env.host.run("web", 50)
    b = env.backend()
    b.start()
    web = ref(env.tick(b), "web")
    env.host.restart_daemon()
    failed = env.tick(b)
    assert [d.ref for d in failed.domains] == [web] and failed.frames == ()
    [err] = b.drain_errors()
    assert (err.operation, err.kind) == ("poll", "read") and "Broken pipe" in err.message
    assert ref(env.tick(b), "web") == web  # reconnected: same UUID and ID, same instance
    assert usage(env.tick(b)) == pytest.approx({"web": 50.0})
    assert [name for name, _ in env.host.calls].count("open") == 2


# --- errors, deadlines ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("code", "kind"),
    [
        (fake_libvirt.VIR_ERR_ACCESS_DENIED, "permission"),
        (fake_libvirt.VIR_ERR_AUTH_FAILED, "permission"),
        (fake_libvirt.VIR_ERR_OPERATION_DENIED, "permission"),
        (fake_libvirt.VIR_ERR_NO_DOMAIN, "not_found"),
        (fake_libvirt.VIR_ERR_OPERATION_INVALID, "not_found"),
        (fake_libvirt.VIR_ERR_OPERATION_UNSUPPORTED, "unsupported"),
        (fake_libvirt.VIR_ERR_NO_SUPPORT, "unsupported"),
        (fake_libvirt.VIR_ERR_ARGUMENT_UNSUPPORTED, "unsupported"),
        (fake_libvirt.VIR_ERR_OPERATION_TIMEOUT, "timeout"),
        (fake_libvirt.VIR_ERR_INVALID_ARG, "write"),
        (fake_libvirt.VIR_ERR_INTERNAL_ERROR, "write"),
    ],
)
def test_libvirt_error_codes_map_to_kinds(code, kind):
    env = Env()
    env.host.run("web", 50)
    b = env.backend()
    b.start()
    web = ref(b.poll(), "web")
    env.host.fail_next("setSchedulerParametersFlags", code, "refused by the fake")
    with pytest.raises(BackendError) as info:
        b.set_cap(web, 30)
    assert (info.value.operation, info.value.kind) == ("set_cap", kind)
    assert "refused by the fake" in str(info.value)
    assert env.host._named("web").sched["global_quota"] == -1


def test_poll_failures_are_recorded_never_raised_and_keep_the_domains():
    env = Env()
    env.host.run("web", 50)
    b = env.backend()
    b.start()
    web = ref(env.tick(b), "web")
    env.host.fail_next("getAllDomainStats", fake_libvirt.VIR_ERR_ACCESS_DENIED, "polkit said no")
    poll = env.tick(b)
    assert [d.ref for d in poll.domains] == [web] and poll.frames == ()
    [err] = b.drain_errors()
    assert (err.operation, err.kind) == ("poll", "permission")
    assert usage(env.tick(b)) == pytest.approx({"web": 50.0})  # over both seconds


def test_host_cpus_from_get_info_reread_and_unknown_after_a_failure(monkeypatch):
    monkeypatch.setattr(HostCpus, "EVERY_POLLS", 2)
    monkeypatch.setattr(HostCpus, "RETRY_POLLS", 1)
    env = Env()
    env.host.cpus = 6
    env.host.run("web", 50)
    b = env.backend()
    assert b.poll().host_cpus is None  # not started
    b.start()

    def reads() -> int:
        return [name for name, _ in env.host.calls].count("getInfo")

    assert [env.tick(b).host_cpus for _ in range(2)] == [6.0, 6.0]
    assert reads() == 1  # at start only
    env.host.cpus = 8
    env.host.fail_next("getInfo", fake_libvirt.VIR_ERR_INTERNAL_ERROR, "cannot read sysfs")
    poll = env.tick(b)
    assert poll.host_cpus is None and usage(poll) == pytest.approx({"web": 50.0})
    [err] = b.drain_errors()
    assert (err.operation, err.kind) == ("host_info", "read") and "sysfs" in str(err)
    assert [env.tick(b).host_cpus for _ in range(2)] == [None, 8.0]  # retried a poll later
    assert reads() == 3


def test_a_get_info_failure_at_start_is_not_fatal():
    env = Env()
    env.host.run("web", 50)
    env.host.fail_next("getInfo", fake_libvirt.VIR_ERR_ACCESS_DENIED, "polkit said no")
    b = env.backend()
    b.start()
    assert env.tick(b).host_cpus is None
    assert [(e.operation, e.kind) for e in b.drain_errors()] == [("host_info", "permission")]


def test_start_fails_with_spawn_when_libvirtd_cannot_be_reached_then_retries():
    env = Env(uri="qemu:///system?socket=/nonexistent")
    env.host.run("web", 50)
    env.host.fail_next("open", fake_libvirt.VIR_ERR_SYSTEM_ERROR, "Failed to connect socket")
    b = env.backend()
    with pytest.raises(BackendError) as info:
        b.start()
    assert (info.value.operation, info.value.kind) == ("connect", "spawn")
    assert "/nonexistent" in str(info.value) and "Failed to connect socket" in str(info.value)
    b.start()  # the loop retries start at every tick
    assert {d.ref.name for d in b.poll().domains} == {"web"}


def test_a_hung_call_times_out_and_the_next_one_uses_a_new_connection():
    env = Env(timeout_s=0.2)
    env.host.run("web", 50)
    b = env.backend()
    b.start()
    web = ref(b.poll(), "web")
    env.host.hang("getAllDomainStats")
    try:
        t0 = time.monotonic()
        poll = env.tick(b)
        assert time.monotonic() - t0 < 30  # bounded: only a hang reaches this
        assert [d.ref for d in poll.domains] == [web]
        [err] = b.drain_errors()
        assert (err.operation, err.kind) == ("poll", "timeout")
    finally:
        env.host.release()
    assert ref(env.tick(b), "web") == web
    assert [name for name, _ in env.host.calls].count("open") == 2


def test_hung_calls_are_bounded_then_fail_at_once():
    env = Env(timeout_s=0.05)
    env.host.run("web", 50)
    b = env.backend()
    b.start()
    env.host.hang("getAllDomainStats")
    env.host.hang("open")
    try:
        for _ in range(MAX_ABANDONED + 3):
            env.tick(b)
        kinds = [(e.operation, e.kind) for e in b.drain_errors()]
        assert set(kinds) == {("poll", "timeout")}
        opened = [name for name, _ in env.host.calls].count("open")
        assert opened <= MAX_ABANDONED  # no new worker once MAX_ABANDONED are blocked
    finally:
        env.host.release()
    deadline = time.monotonic() + 30
    while True:  # the released workers return; calls go through again
        env.tick(b)
        errors = b.drain_errors()
        if not errors and b.poll().domains:
            break
        assert time.monotonic() < deadline, errors


def test_read_caps_fails_whole_at_a_connection_that_hangs():
    env = Env(timeout_s=0.1)
    for name in ("a", "b", "c"):
        env.host.run(name, 50)
    b = env.backend()
    b.start()
    b.poll()
    env.host.hang("lookupByUUIDString")
    try:
        with pytest.raises(BackendError) as info:
            b.read_caps()
        assert (info.value.operation, info.value.kind) == ("read_caps", "timeout")
        assert [name for name, _ in env.host.calls].count("lookupByUUIDString") == 1
    finally:
        env.host.release()


def test_read_caps_has_one_deadline_for_all_domains():
    env = Env(timeout_s=0.3)
    for name in ("a", "b", "c", "d"):
        env.host.run(name, 50)
    b = env.backend()
    b.start()
    b.poll()
    lookup = fake_libvirt.FakeConnection.lookupByUUIDString

    def slow(self, uuid):  # each domain answers within timeout_s, all four do not
        time.sleep(0.12)
        return lookup(self, uuid)

    env.lv.connections[-1].lookupByUUIDString = slow.__get__(env.lv.connections[-1])
    with pytest.raises(BackendError) as info:
        b.read_caps()
    assert (info.value.operation, info.value.kind) == ("read_caps", "timeout")


@pytest.mark.parametrize(
    ("method", "code", "kind"),
    [
        ("open", fake_libvirt.VIR_ERR_INTERNAL_ERROR, "spawn"),
        ("lookupByUUIDString", fake_libvirt.VIR_ERR_SYSTEM_ERROR, "read"),
        ("schedulerParametersFlags", fake_libvirt.VIR_ERR_ACCESS_DENIED, "permission"),
    ],
)
def test_read_caps_never_answers_part_of_the_domains(method, code, kind):
    """libvirtd down or one read refused: the read fails, so no domain looks gone."""
    env = Env()
    for name in ("a", "b"):
        env.host.run(name, 50)
    b = env.backend()
    b.start()
    b.poll()
    assert len(b.read_caps()) == 2
    b._conn = None  # as after libvirtd went away
    for _ in range(2 if method != "open" else 5):
        env.host.fail_next(method, code, "Failed to connect socket: Connection refused")
    with pytest.raises(BackendError) as info:
        b.read_caps()
    assert (info.value.operation, info.value.kind) == ("read_caps", kind)


def test_read_caps_leaves_out_only_the_domains_that_are_gone():
    env = Env()
    for name in ("a", "b", "c"):
        env.host.run(name, 50)
    b = env.backend()
    b.start()
    b.poll()
    env.host.stop("b")
    env.host.stop("c")
    env.host.start("c")  # restarted: a new instance
    assert {r.name for r in b.read_caps()} == {"a"}
    kinds = sorted(e.kind for e in b.drain_errors())
    assert kinds == ["identity", "not_found"]


def test_the_daemon_keeps_the_originals_while_libvirtd_is_down():
    """The CapWriter's read-backs with libvirtd gone prune nothing (finding: read_caps
    returned {} and every original was dropped after three read-backs)."""
    env = Env()
    env.host.run("web", 50, vcpus=2).sched.update(global_period=100_000, global_quota=70_000)
    b = env.backend()
    b.start()
    poll = env.tick(b)
    metrics = Metrics()
    writer = CapWriter(b, metrics, ErrorLog(metrics))
    writer.readback_every_s = 0
    writer.read_initial()
    config = Config(backend="libvirt")
    writer.apply(config, list(poll.domains), np.array([40.0]), [FilterParams()])
    [entry] = writer.state.entries().values()
    assert entry.original_pct == 70
    for _ in range(50):
        env.host.fail_next("open", fake_libvirt.VIR_ERR_INTERNAL_ERROR, "Connection refused")
    b._conn = None
    for _ in range(5):
        writer.verify(config)
    assert [e.original_pct for e in writer.state.entries().values()] == [70]


def test_libvirt_errors_are_not_printed_by_libvirt_itself():
    env = Env()
    env.backend().start()
    [(_name, (handler,))] = [c for c in env.host.calls if c[0] == "registerErrorHandler"]
    assert handler(None, ("error",)) is None


def test_keepalive_is_set_when_asked():
    env = Env(keepalive_s=7)
    env.host.run("web", 50)
    env.backend().start()
    assert env.lv.connections[-1].keepalive == (7, 3)
    env2 = Env()
    env2.backend().start()
    assert env2.lv.connections[-1].keepalive is None


def test_close_closes_the_connection_and_is_final():
    env = Env()
    env.host.run("web", 50)
    b = env.backend()
    b.start()
    b.close()
    b.close()
    assert env.lv.connections[-1].closed
    assert b.poll().domains == () and b.read_caps() == {}
    with pytest.raises(RuntimeError):
        b.start()


# --- configuration, the missing module --------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("libvirt:\n  cap_mode: emulator\n", "cap_mode: must be one of global, vcpu"),
        ("libvirt:\n  period_us: 10\n", "period_us: must be an integer in [100000, "),
        ("libvirt:\n  period_us: 99999\n", "period_us: must be an integer in [100000, "),
        ("libvirt:\n  timeout_s: 0\n", "timeout_s: must be"),
        ("libvirt:\n  timeout_s: 21\n", "timeout_s: must be"),  # within WatchdogSec=60
        ("libvirt:\n  keepalive_s: -1\n", "keepalive_s: must be"),
        ("libvirt:\n  uri: ''\n", "uri: must be a libvirt URI"),
        ("libvirt:\n  url: qemu:///system\n", "libvirt.url: unknown key"),
    ],
)
def test_invalid_libvirt_sections(tmp_path, capsys, text, fragment):
    path = tmp_path / "host.yaml"
    path.write_text(f"backend: libvirt\n{text}")
    assert main(["--config", str(path), "--check"]) == 2
    err = capsys.readouterr().err
    assert fragment in err and f"{path}:" in err


def test_section_keys_reach_the_backend(monkeypatch):
    host = FakeHost()
    monkeypatch.setitem(sys.modules, "libvirt", fake_libvirt.module(host))
    section = {"uri": "qemu+ssh://kvm1/system", "cap_mode": "vcpu", "keepalive_s": 0}
    config = build({"backend": "libvirt", "libvirt": section}, "t.yaml")
    backend, _clock = backends.get("libvirt").create(config)
    expected = LibvirtConfig(uri="qemu+ssh://kvm1/system", cap_mode="vcpu", keepalive_s=0)
    assert backend.config == expected
    backend.start()
    assert ("open", ("qemu+ssh://kvm1/system",)) in host.calls
    assert set(backends.get("libvirt").restart_keys) == set(LibvirtConfig.__dataclass_fields__)


def test_without_libvirt_python_the_daemon_refuses_to_start_and_check_warns(tmp_path):
    shadow = tmp_path / "shadow"
    shadow.mkdir()  # a `libvirt` that fails to import, ahead of any installed one
    (shadow / "libvirt.py").write_text("raise ImportError('No module named libvirt')\n")
    path = tmp_path / "host.yaml"
    path.write_text("backend: libvirt\nstate_file: ''\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(shadow), str(REPO)])}
    cmd = [sys.executable, "-m", "viresad", "--config", str(path)]
    run = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=60)
    assert run.returncode == 2, run.stderr
    assert "libvirt-python" in run.stderr and "viresad[libvirt]" in run.stderr
    assert "Traceback" not in run.stderr
    check = subprocess.run([*cmd, "--check"], env=env, capture_output=True, text=True, timeout=60)
    assert check.returncode == 0 and "warning" in check.stderr and "libvirt-python" in check.stderr


def test_the_module_imports_without_libvirt(monkeypatch):
    monkeypatch.setitem(sys.modules, "libvirt", None)
    with pytest.raises(ImportError, match="libvirt-python"):
        LibvirtBackend(LibvirtConfig())
    config = build({"backend": "libvirt"}, "t.yaml")
    with pytest.raises(ConfigError) as info:
        backends.get("libvirt").create(config)
    assert "t.yaml: backend:" in info.value.problems[0]
