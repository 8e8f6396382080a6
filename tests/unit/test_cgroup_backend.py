"""CgroupBackend (viresad/backends/cgroup.py) on fake v1/v2 trees, and on the real cgroups."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from prometheus_client import CollectorRegistry, generate_latest
from support.cgroup_tree import Tree
from support.paths import DATA

from viresad.backends.base import Backend, BackendError, DomainRef, Throttling
from viresad.backends.cgroup import (
    CgroupBackend,
    CgroupConfig,
    create_groups,
    detect_layout,
    managed_groups,
    move_pid,
    parse_cpu_list,
    remove_groups,
)

NCPU = os.cpu_count() or 1


class Clock:
    """An injected monotonic clock that only moves when told."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def make(tree: Tree, *domains: tuple[str, str], period_us: int = 100_000, sp: float = 1.0):
    clock = Clock()
    config = CgroupConfig(root=str(tree.root), period_us=period_us, domains=domains)
    backend = CgroupBackend(config, sample_period_s=sp, clock=clock)
    return backend, clock


@pytest.fixture(params=[1, 2], ids=["v1", "v2"])
def tree(request: pytest.FixtureRequest, tmp_path: Path) -> Tree:
    t = Tree(tmp_path / "cg", request.param)
    t.add("machine.slice/web", usage_ns=1_000_000_000)
    t.add("machine.slice/db", usage_ns=0)
    return t


DOMS = (("web", "machine.slice/web"), ("db", "machine.slice/db"))


def usage_of(poll) -> dict[str, float]:
    assert len(poll.frames) <= 1
    return {ref.name: pct for f in poll.frames for ref, pct in f.usage_pct}


# ---------------------------------------------------------------------- sampling


def test_usage_from_counter_deltas(tree: Tree) -> None:
    b, clock = make(tree, *DOMS)
    backend: Backend = b  # the protocol, exactly
    backend.start()
    assert b.layout is not None and b.layout.version == tree.version
    tree.usage("machine.slice/web", 1_500_000_000)  # +0.5 s of CPU over 2 s
    tree.usage("machine.slice/db", 3_000_000_000)  # +3 s over 2 s: 1.5 CPUs
    clock.t += 2.0
    poll = backend.poll()
    assert [d.ref.name for d in poll.domains] == ["web", "db"]
    assert all(d.max_vcpus == NCPU for d in poll.domains)
    assert len(poll.frames) == 1 and poll.frames[0].time_s == clock.t
    assert usage_of(poll) == pytest.approx({"web": 25.0, "db": 150.0})
    tree.usage("machine.slice/web", 2_500_000_000)
    clock.t += 1.0
    assert usage_of(backend.poll()) == pytest.approx({"web": 100.0, "db": 0.0})
    assert backend.drain_errors() == []


def test_domids_stable_and_positive(tree: Tree) -> None:
    backend, clock = make(tree, *DOMS)
    backend.start()
    first = [d.ref for d in backend.poll().domains]
    clock.t += 1
    assert [d.ref for d in backend.poll().domains] == first
    assert [r.domid for r in first] == [1, 2]


def test_first_read_of_a_new_group_gives_no_sample(tree: Tree) -> None:
    backend, clock = make(tree, *DOMS, ("late", "late"))
    backend.start()
    errors = backend.drain_errors()
    assert [(e.operation, e.kind) for e in errors] == [("sample", "not_found")]
    tree.add("late", usage_ns=5_000_000_000)
    clock.t += 1
    poll = backend.poll()
    assert "late" in [d.ref.name for d in poll.domains]
    assert "late" not in usage_of(poll)
    tree.usage("late", 5_200_000_000)
    clock.t += 1
    assert usage_of(backend.poll())["late"] == pytest.approx(20.0)


def test_counter_reset_gives_no_sample(tree: Tree) -> None:
    backend, clock = make(tree, *DOMS)
    backend.start()
    tree.usage("machine.slice/web", 100_000_000)  # went down (v1: someone wrote 0)
    clock.t += 1
    poll = backend.poll()
    assert "web" not in usage_of(poll) and "db" in usage_of(poll)
    tree.usage("machine.slice/web", 400_000_000)
    clock.t += 1
    assert usage_of(backend.poll())["web"] == pytest.approx(30.0)


def test_too_short_period_keeps_the_baseline(tree: Tree) -> None:
    backend, clock = make(tree, *DOMS)
    backend.start()
    clock.t += 0.1
    assert backend.poll().frames == ()
    tree.usage("machine.slice/web", 1_400_000_000)
    clock.t += 0.9
    assert usage_of(backend.poll())["web"] == pytest.approx(40.0)  # over the whole 1.0 s


def test_not_started_or_closed_polls_nothing(tree: Tree) -> None:
    backend, _ = make(tree, *DOMS)
    assert backend.poll().domains == ()
    with pytest.raises(BackendError):
        backend.set_cap(DomainRef("web", 1), 50)
    backend.start()
    backend.close()
    backend.close()
    assert backend.poll().domains == ()


def test_missing_group_absent_one_error_new_domid(tree: Tree) -> None:
    backend, clock = make(tree, *DOMS)
    backend.start()
    old = {d.ref.name: d.ref for d in backend.poll().domains}["web"]
    tree.remove("machine.slice/web")
    for _ in range(3):
        clock.t += 1
        poll = backend.poll()
        assert [d.ref.name for d in poll.domains] == ["db"]
        assert "web" not in usage_of(poll)
    errors = backend.drain_errors()
    assert [(e.operation, e.kind) for e in errors] == [("sample", "not_found")]
    assert "web" in errors[0].message
    with pytest.raises(BackendError) as err:
        backend.set_cap(old, 50)
    assert err.value.kind == "identity"
    assert old not in backend.read_caps()
    tree.add("machine.slice/web", usage_ns=7_000_000_000)
    clock.t += 1
    poll = backend.poll()
    new = {d.ref.name: d.ref for d in poll.domains}["web"]
    assert new.domid > max(old.domid, 2) and "web" not in usage_of(poll)
    with pytest.raises(BackendError) as err:
        backend.set_cap(old, 50)  # the old instance's ref never writes the new group
    assert err.value.kind == "identity"
    backend.set_cap(new, 50)
    assert backend.drain_errors() == []


def test_recreated_between_polls_is_a_new_instance(tree: Tree) -> None:
    backend, clock = make(tree, *DOMS)
    backend.start()
    old = backend.poll().domains[0].ref
    for mount in {tree.cpu, tree.acct}:  # the old directory still exists: a new inode
        (mount / "machine.slice/web").rename(mount / "old-web")
    tree.add("machine.slice/web", usage_ns=9_000_000_000)
    for mount in {tree.cpu, tree.acct}:
        shutil.rmtree(mount / "old-web")
    clock.t += 1
    poll = backend.poll()
    new = poll.domains[0].ref
    assert new.name == "web" and new != old and "web" not in usage_of(poll)
    with pytest.raises(BackendError) as err:
        backend.set_cap(old, 30)
    assert err.value.kind == "identity"


def test_throttling_parsed(tree: Tree) -> None:
    backend, clock = make(tree, *DOMS)
    backend.start()
    tree.usage("machine.slice/web", 1_250_000_000, periods=40, throttled=31, t_ns=2_500_000_000)
    clock.t += 1
    poll = backend.poll()
    web = poll.domains[0].ref
    got = dict(poll.throttling)
    assert got[web] == Throttling(40, 31, pytest.approx(2.5), clock.t)
    assert got[poll.domains[1].ref].nr_throttled == 0


GOLDEN = DATA / "metrics-cgroup.golden"


def render(backend: CgroupBackend) -> str:
    registry = CollectorRegistry(auto_describe=True)
    for collector in backend.collectors():
        registry.register(collector)
    return generate_latest(registry).decode()


def test_throttling_series_match_golden_file(tree: Tree) -> None:
    """The backend's own /metrics series: the counters of the last poll, current domains."""
    backend, clock = make(tree, *DOMS, ("gone", "machine.slice/gone"))
    assert render(backend) == ""  # nothing read yet
    tree.add("machine.slice/gone", usage_ns=0)
    backend.start()
    tree.usage("machine.slice/web", 1_250_000_000, periods=40, throttled=31, t_ns=2_500_000_000)
    tree.usage("machine.slice/db", 0, periods=7, throttled=0, t_ns=0)
    tree.remove("machine.slice/gone")  # vanished: no series
    clock.t += 1
    backend.poll()
    text = render(backend)
    if os.environ.get("VIRESAD_UPDATE_GOLDEN"):
        GOLDEN.write_text(text)
    assert text == GOLDEN.read_text()


def test_read_errors_are_recorded_not_raised(tree: Tree) -> None:
    backend, clock = make(tree, *DOMS)
    backend.start()
    name = "cpu.stat" if tree.version == 2 else "cpuacct.usage"
    (tree.acct / "machine.slice/web" / name).write_text("garbage here\n")
    counter = tree.acct / "machine.slice/db" / name
    counter.unlink()
    counter.mkdir()  # reading it fails with EISDIR
    clock.t += 1
    poll = backend.poll()
    assert [d.ref.name for d in poll.domains] == ["web", "db"]  # still there, no sample
    assert poll.frames == ()
    kinds = sorted((e.operation, e.kind) for e in backend.drain_errors())
    assert kinds == [("sample", "parse"), ("sample", "read")]


# ---------------------------------------------------------------------- caps


def refs(backend: CgroupBackend) -> dict[str, DomainRef]:
    return {d.ref.name: d.ref for d in backend.poll().domains}


def test_caps_in_kernel_formats(tree: Tree) -> None:
    backend, _ = make(tree, *DOMS)
    backend.start()
    r = refs(backend)
    backend.set_cap(r["web"], 25)
    backend.set_cap(r["db"], 150)
    if tree.version == 2:
        assert tree.quota_file("machine.slice/web") == "25000 100000"
        assert tree.quota_file("machine.slice/db") == "150000 100000"
    else:
        assert tree.quota_file("machine.slice/web") == "25000"
        assert (tree.cpu / "machine.slice/web/cpu.cfs_period_us").read_text() == "100000\n"
    assert backend.read_caps() == {r["web"]: 25, r["db"]: 150}
    backend.remove_cap(r["web"])
    expected = "max 100000" if tree.version == 2 else "-1"
    assert tree.quota_file("machine.slice/web") == expected
    assert backend.read_caps() == {r["web"]: 0, r["db"]: 150}


def test_period_written_first_when_it_differs(tree: Tree) -> None:
    backend, _ = make(tree, *DOMS, period_us=200_000)
    backend.start()
    r = refs(backend)
    backend.set_cap(r["web"], 33)
    if tree.version == 2:
        assert tree.quota_file("machine.slice/web") == "66000 200000"
    else:
        assert (tree.cpu / "machine.slice/web/cpu.cfs_period_us").read_text() == "200000"
        assert tree.quota_file("machine.slice/web") == "66000"
    backend.remove_cap(r["web"])
    assert tree.quota_file("machine.slice/web") == ("max 200000" if tree.version == 2 else "-1")


def test_the_smallest_cap_is_the_kernels_smallest_quota_and_reads_back(tree: Tree) -> None:
    backend, _ = make(tree, *DOMS, period_us=100_000)  # the smallest period allowed
    backend.start()
    web = refs(backend)["web"]
    backend.set_cap(web, 1)
    assert tree.quota_file("machine.slice/web").split()[0] == "1000"
    assert backend.read_caps()[web] == 1  # as written: no read-back mismatch


def test_a_period_below_100_ms_is_refused() -> None:
    # Below it a small cap would be under the kernel's 1000-us quota floor and written higher.
    with pytest.raises(ValueError, match=r"period_us"):
        CgroupBackend(CgroupConfig(period_us=50_000))


def test_read_caps_rounding_and_formats(tree: Tree, tmp_path: Path) -> None:
    tree.add("a", quota_us=33_333, period_us=100_000)
    tree.add("b", quota_us=1000, period_us=1_000_000)  # 0.1 %: still capped, reads 1
    tree.add("c", quota_us=250_000, period_us=50_000)
    backend, _ = make(tree, ("a", "a"), ("b", "b"), ("c", "c"), ("web", "machine.slice/web"))
    backend.start()
    caps = {ref.name: cap for ref, cap in backend.read_caps().items()}
    assert caps == {"a": 33, "b": 1, "c": 500, "web": 0}


@pytest.mark.parametrize("bad", [True, 25.0, "25", 0, -5, 100 * NCPU + 1])
def test_set_cap_refusals(tree: Tree, bad: object) -> None:
    backend, _ = make(tree, *DOMS)
    backend.start()
    before = tree.quota_file("machine.slice/web")
    with pytest.raises(ValueError):
        backend.set_cap(refs(backend)["web"], bad)  # type: ignore[arg-type]
    assert tree.quota_file("machine.slice/web") == before


def test_set_cap_identity_refusals(tree: Tree) -> None:
    backend, _ = make(tree, *DOMS)
    backend.start()
    web = refs(backend)["web"]
    for ref in (DomainRef("web", web.domid + 10), DomainRef("nope", web.domid)):
        with pytest.raises(BackendError) as err:
            backend.set_cap(ref, 50)
        assert err.value.kind in ("identity", "not_found")
    backend.set_cap(web, 100 * NCPU)


def test_cap_limit_from_cpuset(tmp_path: Path) -> None:
    tree = Tree(tmp_path / "cg", 2)
    tree.add("pinned")
    tree.add("pinned/inner")
    (tree.cpu / "pinned/cpuset.cpus.effective").write_text("0-3,6\n")
    backend, _ = make(tree, ("inner", "pinned/inner"))
    backend.start()
    (info,) = backend.poll().domains
    assert info.max_vcpus == 5  # inherited from the nearest ancestor with a cpuset
    backend.set_cap(info.ref, 500)
    with pytest.raises(ValueError):
        backend.set_cap(info.ref, 501)


def test_v1_cap_limit_from_cpuset_mount(tmp_path: Path) -> None:
    tree = Tree(tmp_path / "cg", 1)
    tree.add("g")
    cpuset = tree.root / "cpuset"
    cpuset.mkdir()
    (cpuset / "cpuset.cpus").write_text("0-7\n")
    (cpuset / "cpuset.effective_cpus").write_text("0-7\n")
    (cpuset / "g").mkdir()
    (cpuset / "g/cpuset.effective_cpus").write_text("1\n")
    backend, _ = make(tree, ("g", "g"))
    backend.start()
    assert backend.poll().domains[0].max_vcpus == 1


def test_write_errors_become_backend_errors(tree: Tree) -> None:
    backend, _ = make(tree, *DOMS)
    backend.start()
    web = refs(backend)["web"]
    name = "cpu.max" if tree.version == 2 else "cpu.cfs_quota_us"
    target = tree.cpu / "machine.slice/web" / name
    target.unlink()
    with pytest.raises(BackendError) as err:
        backend.set_cap(web, 40)
    assert (err.value.operation, err.value.kind) == ("set_cap", "not_found")
    assert not target.exists()  # never created
    target.mkdir()  # opening it for writing fails with EISDIR
    with pytest.raises(BackendError) as err:
        backend.remove_cap(web)
    assert (err.value.operation, err.value.kind) == ("remove_cap", "write")
    errors_before = backend.drain_errors()
    caps = backend.read_caps()
    assert web not in caps and refs(backend)["db"] in caps
    assert [e.operation for e in backend.drain_errors()] == ["read_caps"]
    assert errors_before == []


# ---------------------------------------------------------------------- layout and config


def test_combined_v1_mount(tmp_path: Path) -> None:
    tree = Tree(tmp_path / "cg", 1, combined=True)
    tree.add("g", usage_ns=0)
    backend, clock = make(tree, ("g", "g"))
    backend.start()
    assert backend.layout is not None and backend.layout.cpu == backend.layout.cpuacct
    tree.usage("g", 600_000_000)
    clock.t += 1
    poll = backend.poll()
    assert usage_of(poll) == pytest.approx({"g": 60.0})
    backend.set_cap(poll.domains[0].ref, 60)
    assert tree.quota_file("g") == "60000"


def test_no_cgroup_controller_fails_start(tmp_path: Path) -> None:
    (tmp_path / "cpu").mkdir()
    backend = CgroupBackend(CgroupConfig(root=str(tmp_path), domains=(("g", "g"),)))
    with pytest.raises(BackendError) as err:
        backend.start()
    assert (err.value.operation, err.value.kind) == ("start", "not_found")
    (tmp_path / "cpu/cpu.cfs_quota_us").write_text("-1\n")
    with pytest.raises(BackendError, match="cpuacct"):
        detect_layout(tmp_path)


@pytest.mark.parametrize("rel", ["", ".", "./", "/sys/fs/cgroup/x", "../x", "a/../../b"])
def test_root_group_and_escapes_refused(rel: str) -> None:
    with pytest.raises(ValueError):
        CgroupBackend(CgroupConfig(domains=(("d", rel),)))


def test_bad_construction_arguments() -> None:
    with pytest.raises(ValueError):
        CgroupBackend(CgroupConfig(domains=(("a", "x"), ("b", "x/"))))
    with pytest.raises(ValueError):
        CgroupBackend(CgroupConfig(period_us=999))
    with pytest.raises(ValueError):
        CgroupBackend(CgroupConfig(), sample_period_s=0)


def test_host_cpus_are_the_union_of_the_groups_cpusets(tmp_path: Path) -> None:
    tree = Tree(tmp_path / "cg", 2)
    for rel, cpus in (("a", "0-3\n"), ("b", "2-5,8\n"), ("c", "")):
        tree.add(rel)
        (tree.cpu / rel / "cpuset.cpus.effective").write_text(cpus)
    backend, clock = make(tree, ("a", "a"), ("b", "b"))
    backend.start()
    clock.t += 1
    poll = backend.poll()
    assert [d.max_vcpus for d in poll.domains] == [4, 5]
    assert poll.host_cpus == 7.0  # 0-5 and 8: CPUs 2 and 3 count once
    backend, clock = make(tree, ("a", "a"), ("c", "c"))  # c: an empty cpuset, no ancestor's
    backend.start()
    assert backend.poll().host_cpus == float(NCPU)  # c may run anywhere
    tree.remove("a")
    tree.remove("c")
    assert backend.poll().host_cpus is None  # no group left to tell


def test_host_cpus_without_a_cpuset_are_the_machines(tree: Tree) -> None:
    backend, clock = make(tree, *DOMS)
    assert backend.poll().host_cpus is None  # not started
    backend.start()
    clock.t += 1
    assert backend.poll().host_cpus == float(NCPU)


def test_parse_cpu_list() -> None:
    assert parse_cpu_list("0-3,6,8-9\n") == 7
    assert parse_cpu_list("0-3,2-4,4") == 5  # overlaps count once
    assert parse_cpu_list("") == 0
    with pytest.raises(ValueError):
        parse_cpu_list("3-1")


# ---------------------------------------------------------------------- testbed helpers


@pytest.mark.parametrize("version", [1, 2])
def test_create_and_remove_groups_on_fake_tree(tmp_path: Path, version: int) -> None:
    tree = Tree(tmp_path / "cg", version)
    # (a fake v2 parent has no cgroup.controllers of its own: nest only in v1)
    top = "tb/" if version == 1 else ""
    config = CgroupConfig(root=str(tree.root), domains=(("a", f"{top}a"), ("b", f"{top}b")))
    mounts = {tree.cpu, tree.acct}
    tree.add("old")  # an existing group is left alone
    with managed_groups(config) as created:
        assert len(created) == (3 if top else 2) * len(mounts)
        for mount in mounts:
            assert (mount / top / "a").is_dir() and (mount / top / "b").is_dir()
        if version == 2:
            assert (tree.root / "cgroup.subtree_control").read_text() == "+cpu"
    for mount in mounts:
        assert not (mount / top / "a").exists() and not (mount / top / "b").exists()
        assert not (mount / "tb").exists() and (mount / "old").is_dir()


def test_remove_groups_refuses_the_root(tmp_path: Path) -> None:
    tree = Tree(tmp_path / "cg", 1)
    config = CgroupConfig(root=str(tree.root), domains=(("a", "a"),))
    with pytest.raises(BackendError):
        remove_groups(config, [tree.cpu])
    assert tree.cpu.is_dir()


def test_move_pid_writes_both_v1_hierarchies(tmp_path: Path) -> None:
    tree = Tree(tmp_path / "cg", 1)
    tree.add("g")
    config = CgroupConfig(root=str(tree.root), domains=(("g", "g"),))
    move_pid(config, "g", 4242)
    assert (tree.cpu / "g/cgroup.procs").read_text() == "4242"
    assert (tree.acct / "g/cgroup.procs").read_text() == "4242"
    with pytest.raises(ValueError):
        move_pid(config, "g", True)
    with pytest.raises(BackendError):
        move_pid(config, "nope", 1)


# ---------------------------------------------------------------------- the real thing


REAL_ROOT = "/sys/fs/cgroup"


@pytest.fixture
def real_group() -> Iterator[CgroupConfig]:
    if os.geteuid() != 0:
        pytest.skip("real cgroup test needs root")
    config = CgroupConfig(
        root=REAL_ROOT, period_us=100_000, domains=(("busy", f"viresad-test-{os.getpid()}"),)
    )
    try:
        created = create_groups(config)
    except BackendError as exc:
        pytest.skip(f"no writable cgroup cpu controller at {REAL_ROOT}: {exc}")
    try:
        yield config
    finally:
        remove_groups(config, created)


def test_real_cgroup_cap_is_enforced(real_group: CgroupConfig) -> None:
    child = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        move_pid(real_group, "busy", child.pid)
        backend = CgroupBackend(real_group, sample_period_s=0.5)
        backend.start()
        (info,) = backend.poll().domains
        backend.set_cap(info.ref, 25)
        assert backend.read_caps() == {info.ref: 25}
        time.sleep(0.3)  # let the quota bite
        before = dict(backend.poll().throttling).get(info.ref)  # baseline after the transition
        samples: list[float] = []
        for _ in range(6):
            time.sleep(0.5)
            poll = backend.poll()
            samples.extend(pct for f in poll.frames for _, pct in f.usage_pct)
        after = dict(poll.throttling)[info.ref]
        mean = sum(samples) / len(samples)
        assert len(samples) >= 4  # one per 0.5 s period; a loaded machine may merge some
        assert 0.0 < mean <= 33.0, samples  # the cap bites; a busy host may give less
        assert before is not None and after.nr_throttled > before.nr_throttled
        assert after.throttled_s > before.throttled_s
        backend.remove_cap(info.ref)
        assert backend.read_caps() == {info.ref: 0}
        assert backend.drain_errors() == []
        backend.close()
    finally:
        child.kill()
        child.wait()


def test_real_remove_groups_moves_processes_out(real_group: CgroupConfig) -> None:
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        move_pid(real_group, "busy", child.pid)
        rel = real_group.domains[0][1]
        assert f":/{rel}\n" in Path(f"/proc/{child.pid}/cgroup").read_text()
        remove_groups(real_group)  # the child is still in it: moved to the parent first
        assert f":/{rel}\n" not in Path(f"/proc/{child.pid}/cgroup").read_text()
        assert not (Path(REAL_ROOT) / "cpu" / rel).exists()
        assert child.poll() is None
    finally:
        child.kill()
        child.wait()


DUTY = (
    "import time\n"
    "while True:\n"
    "    t = time.perf_counter()\n"
    "    while time.perf_counter() - t < 0.03: pass\n"
    "    time.sleep(0.07)\n"
)


def test_real_cgroup_under_the_control_loop(real_group: CgroupConfig) -> None:
    """The daemon's loop on a real cgroup: the cap written is the measured usage / c."""
    import threading

    from viresad.clock import RealClock
    from viresad.config import Config
    from viresad.loop import ControlLoop
    from viresad.metrics import Metrics
    from viresad.params import FilterParams

    child = subprocess.Popen([sys.executable, "-c", DUTY])
    try:
        move_pid(real_group, "busy", child.pid)
        config = Config(
            backend="cgroup",
            sections={"cgroup": real_group},
            sample_period=1.0,
            interval=1.0,
            controller=FilterParams(filter="last"),
        )
        backend = CgroupBackend(real_group, sample_period_s=1.0)
        loop = ControlLoop(config, backend, RealClock(), Metrics(process=False))
        loop.start()
        snaps = []
        loop.run(threading.Event(), snaps.append, max_intervals=5)
        throttling = dict(backend.poll().throttling)
        backend.close()
        last = snaps[-1].domains[0]
        assert 5 <= last.usage_pct <= 40, last  # a 30 % duty cycle (less on a busy machine)
        assert abs(last.cap_pct - max(20.0, last.usage_pct / 0.8)) <= 1.0, last
        assert next(iter(throttling.values())).nr_periods > 0
    finally:
        child.kill()
        child.wait()
