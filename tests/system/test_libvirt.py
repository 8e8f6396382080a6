"""The libvirt backend against a real libvirtd (Debian 12's, QEMU driver), started and stopped
by this module, with guests under QEMU TCG (no KVM needed).

The guest is a 4-KiB disk whose boot sector is `jmp $`: SeaBIOS boots it and its one vCPU
spins at 100 % of a host CPU, so a cap shows in the domain's CPU time. libvirtd runs in the
foreground with its sockets in a private folder (`qemu:///system?socket=...`); its state
folders are the system's (/run/libvirt, /var/lib/libvirt), so the module skips when another
libvirtd is running. It also skips, with the reason, when it is not root, libvirtd, QEMU or
libvirt-python are missing (`contrib/libvirt/install.sh`, `pip install '.[libvirt]'`), the
daemon does not come up, or libvirt cannot cap here (no cgroup cpu controller). Guests are
destroyed and libvirtd stopped after the module, whatever happens. About a minute.

The measured figures are printed (`pytest -s -rs tests/system/test_libvirt.py`).
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import time
import uuid as uuidlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from support.daemon_proc import DaemonProcess, wait_until

from viresad import backends
from viresad.backends.base import Backend, BackendError, DomainRef
from viresad.config import build

LIBVIRTD = "/usr/sbin/libvirtd"
QEMU = "/usr/bin/qemu-system-x86_64"
SYSTEM_SOCKET = Path("/run/libvirt/libvirt-sock")
CAP_PCT = 30
TOLERANCE_PCT = 5.0  # above the cap: the CFS quota is enforced per 100-ms period


def _unavailable() -> str | None:
    if os.geteuid() != 0:
        return "needs root (libvirtd's QEMU driver and cgroups)"
    for tool in (LIBVIRTD, QEMU):
        if not os.access(tool, os.X_OK):
            return f"{tool} is missing (run contrib/libvirt/install.sh as root)"
    try:
        import libvirt  # noqa: F401
    except ImportError as exc:
        return f"libvirt-python is missing ({exc}): pip install '.[libvirt]'"
    if SYSTEM_SOCKET.exists():
        return f"another libvirtd is running ({SYSTEM_SOCKET}); this module starts its own"
    return None


REASON = _unavailable()
pytestmark = pytest.mark.skipif(REASON is not None, reason=REASON or "")

GUEST_XML = """<domain type='qemu'>
  <name>{name}</name>
  <uuid>{uuid}</uuid>
  <memory unit='MiB'>32</memory>
  <vcpu>{vcpus}</vcpu>
  <os><type arch='x86_64' machine='pc'>hvm</type><boot dev='hd'/></os>
  <devices>
    <emulator>{qemu}</emulator>
    <disk type='file' device='disk'>
      <driver name='qemu' type='raw'/><source file='{image}'/><target dev='hda' bus='ide'/>
    </disk>
    <video><model type='none'/></video>
    <memballoon model='none'/>
  </devices>
</domain>
"""


class Host:
    """libvirtd in the foreground on a private socket, and a connection of the test's own."""

    def __init__(self, folder: Path, libvirt: Any) -> None:
        self.folder = folder
        self.libvirt = libvirt
        (folder / "run").mkdir(exist_ok=True)
        self.log = folder / "libvirtd.log"
        self.conf = folder / "libvirtd.conf"
        self.conf.write_text(
            f'unix_sock_dir = "{folder / "run"}"\n'
            'unix_sock_rw_perms = "0700"\n'
            'auth_unix_rw = "none"\n'
            'auth_unix_ro = "none"\n'
            f'log_outputs = "3:file:{self.log}"\n'
        )
        self.uri = f"qemu:///system?socket={folder / 'run' / 'libvirt-sock'}"
        self.proc: subprocess.Popen | None = None
        self.conn: Any = None

    def start(self) -> str | None:
        """Start libvirtd and connect; why it could not, or None."""
        lv = self.libvirt
        with open(self.folder / "libvirtd.out", "ab") as out:
            self.proc = subprocess.Popen(
                [LIBVIRTD, "--config", str(self.conf), "--pid-file", str(self.folder / "pid")],
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
            )
        proc = self.proc

        def connect() -> Any:
            if proc.poll() is not None:
                return "exited"
            try:
                conn = lv.open(self.uri)
                conn.getCapabilities()  # the QEMU driver is up
                return conn
            except lv.libvirtError:
                return None

        conn = wait_until(connect, 60)
        if conn is None or conn == "exited":
            tail = self.log.read_text(errors="replace")[-1500:] if self.log.exists() else ""
            return f"libvirtd did not come up (exit status {proc.poll()}): {tail}"
        self.conn = conn
        return None

    def stop(self) -> None:
        if self.conn is not None:
            with contextlib.suppress(self.libvirt.libvirtError):
                self.conn.close()
            self.conn = None
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGCONT)  # in case a test froze it
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def spin(self, name: str, vcpus: int = 1) -> Any:
        """Start a transient guest `name` (a new UUID) whose first vCPU spins (the others stay
        halted, as the BIOS leaves them); wait until it does."""
        image = self.folder / "spin.img"
        if not image.exists():
            sector = bytearray(4096)
            sector[0:2] = b"\xeb\xfe"  # jmp $
            sector[510:512] = b"\x55\xaa"  # the boot signature
            image.write_bytes(bytes(sector))
        xml = GUEST_XML.format(name=name, uuid=uuidlib.uuid4(), qemu=QEMU, image=image, vcpus=vcpus)
        dom = self.conn.createXML(xml, 0)
        start = cpu_ns(dom)
        wait_until(lambda: cpu_ns(dom) - start > 5e8, 60, f"{name} burning CPU")
        return dom

    def destroy_all(self) -> None:
        for dom in self.conn.listAllDomains(self.libvirt.VIR_CONNECT_LIST_DOMAINS_ACTIVE):
            with contextlib.suppress(self.libvirt.libvirtError):
                dom.destroy()


def cpu_ns(dom: Any) -> int:
    return int(dom.getCPUStats(True)[0]["cpu_time"])


def _kill_leftover_guests(names: list[str]) -> None:
    """QEMU outlives a libvirtd that dies: end the guests of this module by their pid files."""
    for name in names:
        pidfile = Path("/run/libvirt/qemu") / f"{name}.pid"
        with contextlib.suppress(OSError, ValueError):
            os.kill(int(pidfile.read_text().strip()), signal.SIGKILL)


GUESTS = [
    "viresad-probe",
    "viresad-spin",
    "viresad-vcpus",
    "viresad-redefined",
    "viresad-restore",
    "viresad-hang",
]


@pytest.fixture(scope="module")
def host(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Host]:
    import libvirt

    libvirt.registerErrorHandler(lambda _ctx, _err: None, None)  # raised, not printed
    h = Host(tmp_path_factory.mktemp("libvirtd"), libvirt)
    try:
        problem = h.start()
        if problem is not None:
            pytest.skip(problem)
        try:
            dom = h.spin("viresad-probe")
        except (libvirt.libvirtError, AssertionError) as exc:
            pytest.skip(f"QEMU guests cannot run here: {exc}")
        params = dom.schedulerParametersFlags(libvirt.VIR_DOMAIN_AFFECT_LIVE)
        dom.destroy()
        if "global_quota" not in params:
            pytest.skip(f"libvirt cannot cap guests here (no cgroup cpu controller?): {params}")
        yield h
    finally:
        if h.conn is not None:
            with contextlib.suppress(Exception):
                h.destroy_all()
        h.stop()
        _kill_leftover_guests(GUESTS)


def make_backend(host: Host) -> Backend:
    settings = {"backend": "libvirt", "libvirt": {"uri": host.uri}, "sample_period": 1}
    config = build(settings, "test_libvirt")
    backend, _clock = backends.get("libvirt").create(config)
    return backend


def ref_of(backend: Backend, name: str) -> DomainRef:
    refs = wait_until(
        lambda: [d.ref for d in backend.poll().domains if d.ref.name == name], 30, name
    )
    assert refs
    return refs[0]


def mean_usage(backend: Backend, dom: Any, ref: DomainRef, seconds: float) -> tuple[float, float]:
    """The backend's mean usage of `ref` over the polls of `seconds` (one a second), and the
    domain's own getCPUStats over the same time, both in % of one CPU."""
    backend.poll()  # a fresh baseline: the window starts here
    t0, ns0 = time.monotonic(), cpu_ns(dom)
    samples: list[float] = []
    deadline = t0 + seconds
    while time.monotonic() < deadline:
        time.sleep(1.0)
        poll = backend.poll()
        samples += [pct for f in poll.frames for r, pct in f.usage_pct if r == ref]
    own = 100.0 * (cpu_ns(dom) - ns0) / (1e9 * (time.monotonic() - t0))
    assert samples, "no sample of the guest"
    return sum(samples) / len(samples), own


def test_a_spinning_guest_capped_at_30_reads_30(host: Host) -> None:
    dom = host.spin("viresad-spin")
    backend = make_backend(host)
    try:
        backend.start()
        ref = ref_of(backend, "viresad-spin")
        assert backend.read_caps()[ref] == 0
        uncapped, uncapped_own = mean_usage(backend, dom, ref, 6)
        backend.set_cap(ref, CAP_PCT)
        live = dom.schedulerParametersFlags(host.libvirt.VIR_DOMAIN_AFFECT_LIVE)
        assert (live["global_quota"], live["global_period"]) == (30_000, 100_000)
        assert backend.read_caps()[ref] == CAP_PCT
        capped, capped_own = mean_usage(backend, dom, ref, 12)
        print(
            f"\nlibvirt: spinning guest uncapped {uncapped:.1f} % (getCPUStats "
            f"{uncapped_own:.1f} %), capped at {CAP_PCT}: {capped:.1f} % "
            f"(getCPUStats {capped_own:.1f} %)"
        )
        assert capped <= CAP_PCT + TOLERANCE_PCT and capped_own <= CAP_PCT + TOLERANCE_PCT
        assert capped > 5.0  # still running: the cap limits it, it does not stop it
        assert abs(capped - capped_own) < TOLERANCE_PCT  # the backend reads libvirt's figure
        backend.remove_cap(ref)
        assert backend.read_caps()[ref] == 0
        assert dom.schedulerParametersFlags(host.libvirt.VIR_DOMAIN_AFFECT_LIVE)["global_quota"] < 0
        assert backend.drain_errors() == []
    finally:
        backend.close()
        dom.destroy()


def test_vcpu_mode_gives_one_busy_vcpu_of_two_half_the_cap(host: Host) -> None:
    """cap_mode: vcpu on a 2-vCPU guest whose one vCPU spins: vcpu_quota = cap / 2 on each,
    so the busy vCPU gets half the cap (the limitation docs/operating.md describes)."""
    dom = host.spin("viresad-vcpus", vcpus=2)
    section = {"uri": host.uri, "cap_mode": "vcpu"}
    config = build({"backend": "libvirt", "libvirt": section, "sample_period": 1}, "vcpu")
    backend, _clock = backends.get("libvirt").create(config)
    try:
        backend.start()
        ref = ref_of(backend, "viresad-vcpus")
        assert [d.max_vcpus for d in backend.poll().domains if d.ref == ref] == [2]
        backend.set_cap(ref, 60)
        live = dom.schedulerParametersFlags(host.libvirt.VIR_DOMAIN_AFFECT_LIVE)
        assert (live["vcpu_quota"], live["vcpu_period"], live["global_quota"]) == (
            30_000,
            100_000,
            -1,
        )
        assert backend.read_caps()[ref] == 60
        capped, own = mean_usage(backend, dom, ref, 8)
        print(f"\nlibvirt: cap_mode vcpu, 2 vCPUs (one busy), cap 60: {capped:.1f} % ({own:.1f} %)")
        assert capped <= 30 + TOLERANCE_PCT
        backend.remove_cap(ref)
        live = dom.schedulerParametersFlags(host.libvirt.VIR_DOMAIN_AFFECT_LIVE)
        assert live["vcpu_quota"] < 0 and backend.read_caps()[ref] == 0
    finally:
        backend.close()
        dom.destroy()


def test_a_redefined_guest_is_a_new_instance_and_the_old_ref_writes_nothing(host: Host) -> None:
    backend = make_backend(host)
    dom = host.spin("viresad-redefined")
    try:
        backend.start()
        old = ref_of(backend, "viresad-redefined")
        dom.destroy()
        dom = host.spin("viresad-redefined")  # same name, new UUID, new ID
        new = wait_until(
            lambda: next(
                (
                    d.ref
                    for d in backend.poll().domains
                    if d.ref.name == "viresad-redefined" and d.ref != old
                ),
                None,
            ),
            30,
            "the new instance",
        )
        assert new is not None and new.domid != old.domid
        with pytest.raises(BackendError) as info:
            backend.set_cap(old, CAP_PCT)
        assert info.value.kind == "identity"
        assert dom.schedulerParametersFlags(host.libvirt.VIR_DOMAIN_AFFECT_LIVE)["global_quota"] < 0
        backend.set_cap(new, CAP_PCT)
        assert backend.read_caps()[new] == CAP_PCT
    finally:
        backend.close()
        dom.destroy()


def test_the_daemon_caps_a_guest_and_on_exit_restores_the_quota_found(
    host: Host, tmp_path: Path
) -> None:
    """The real daemon process on the real libvirtd: a quota set by hand (90 %) is read at
    start, viresad writes its own caps, and SIGTERM with on_exit: restore puts 90 % back."""
    dom = host.spin("viresad-restore")
    live = host.libvirt.VIR_DOMAIN_AFFECT_LIVE
    try:
        dom.setSchedulerParametersFlags({"global_period": 100_000, "global_quota": 90_000}, live)
        config = tmp_path / "host.yaml"
        config.write_text(
            "backend: libvirt\n"
            f"libvirt:\n  uri: '{host.uri}'\n"
            "sample_period: 1\ninterval: 2\non_exit: restore\nstate_file: ''\n"
            "metrics:\n  listen: ''\n"
            "controller:\n  a_min: 20\n  a_max: 60\n"
        )
        daemon = DaemonProcess(config)
        try:
            daemon.wait_for("started: backend libvirt", 30)

            def quota() -> int:
                return dom.schedulerParametersFlags(live)["global_quota"]

            # a spinning guest wants more than a_max: viresad caps it at 60 %
            assert wait_until(lambda: quota() == 60_000, 60, "viresad's cap of 60 %")
            assert daemon.stop(30) == 0
        finally:
            daemon.stop()
        assert quota() == 90_000, daemon.lines[-20:]
    finally:
        dom.destroy()


def test_a_frozen_then_restarted_libvirtd_costs_polls_not_the_guest(host: Host) -> None:
    """SIGSTOP on libvirtd: a poll gives up after timeout_s and keeps the guest; after SIGCONT
    sampling resumes. A libvirtd restart (the guest outlives it): the backend connects again
    and the guest is the same instance, capped through the new daemon."""
    dom = host.spin("viresad-hang")
    uuid = dom.UUIDString()
    section = {"uri": host.uri, "timeout_s": 2, "keepalive_s": 1}
    config = build({"backend": "libvirt", "libvirt": section, "sample_period": 1}, "hang")
    backend, _clock = backends.get("libvirt").create(config)

    def sampled(ref: DomainRef) -> bool:
        return any(r == ref for f in backend.poll().frames for r, _ in f.usage_pct)

    try:
        backend.start()
        ref = ref_of(backend, "viresad-hang")
        assert host.proc is not None
        host.proc.send_signal(signal.SIGSTOP)
        try:
            t0 = time.monotonic()
            poll = backend.poll()
            waited_s = time.monotonic() - t0
            assert ref in [d.ref for d in poll.domains] and poll.frames == ()
            assert ("poll", "timeout") in {(e.operation, e.kind) for e in backend.drain_errors()}
            print(f"\nlibvirt: a poll of the frozen libvirtd returned after {waited_s:.1f} s")
        finally:
            host.proc.send_signal(signal.SIGCONT)
        wait_until(lambda: sampled(ref), 60, "samples after SIGCONT")
        host.stop()
        assert host.start() is None
        dom = host.conn.lookupByUUIDString(uuid)
        assert dom.isActive()  # QEMU outlived libvirtd
        wait_until(lambda: sampled(ref), 60, "samples after the restart")
        backend.set_cap(ref, CAP_PCT)
        assert (
            dom.schedulerParametersFlags(host.libvirt.VIR_DOMAIN_AFFECT_LIVE)["global_quota"]
            == 30_000
        )
        kinds = {e.kind for e in backend.drain_errors()}
        assert kinds <= {"timeout", "read", "spawn"}, kinds
    finally:
        backend.close()
        with contextlib.suppress(host.libvirt.libvirtError):
            dom.destroy()
