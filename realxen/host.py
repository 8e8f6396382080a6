"""A real Xen 4.17 host under QEMU (TCG) for viresad's integration tests and benchmarks.

    from realxen.host import boot, preflight
    reason = preflight()              # None, or why this machine cannot run it
    with boot("credit2") as host:     # builds the images if needed (cached), boots Xen
        host.create_guest("g1", duty_pct=40)
        host.caps()                   # {"Domain-0": 0, "g1": 0} from xl sched-credit2
        host.start_daemon(config_yaml)
    # powered off (QEMU killed by its pid file if need be), even after an exception

The images come from realxen/build.sh (cached in $VIRESAD_REALXEN_CACHE, default
/var/cache/viresad-realxen). Each boot gets a run folder whose share/ is Dom0's /mnt/host:
viresad's source (src/), its dependencies unpacked (pylib/), configs, logs and recordings.
Dom0 is driven through its command server (realxen/xcmd.py) on a 127.0.0.1 port.
"""

from __future__ import annotations

import compileall
import contextlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path

# The hypervisor's view is parsed independently of viresad's parsers (it is the truth the
# tests check viresad against), by the same code host-side and in Dom0.
from realxen.recorder import parse_caps

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
CACHE = Path(os.environ.get("VIRESAD_REALXEN_CACHE", "/var/cache/viresad-realxen"))
SCHED_COMMAND = {"credit2": "sched-credit2", "credit": "sched-credit"}
MIN_FREE_MEM_KB = 3 * 1024 * 1024
REQUIRED_TOOLS = ("qemu-system-x86_64",)
BUILD_TOOLS = ("debootstrap", "cpio", "apt-get", "dpkg")


class HostError(RuntimeError):
    pass


@dataclass
class Result:
    rc: int
    stdout: str
    stderr: str


def host_config(**settings: object) -> str:
    """config/host.yaml with each `key: value` replaced (the first uncommented line that sets
    the key, at any indentation; its comment kept): what a run here gives the daemon.
    Values are written as YAML scalars: booleans lowercase, the rest as str() gives them."""
    text = (REPO / "config" / "host.yaml").read_text()
    for key, value in settings.items():
        scalar = str(value).lower() if isinstance(value, bool) else str(value)
        text, found = re.subn(
            rf"(?m)^([ \t]*{re.escape(key)}:)[ \t]*[^\s#]+",
            lambda m, v=scalar: f"{m.group(1)} {v}",
            text,
            count=1,
        )
        if not found:
            raise HostError(f"config/host.yaml has no `{key}:` line to set")
    return text


def mem_available_kb() -> int:
    with open("/proc/meminfo") as fh:
        for line in fh:
            if line.startswith("MemAvailable:"):
                return int(line.split()[1])
    return 0


def cached_images() -> Path | None:
    """The newest complete image folder in the cache, if any (no apt look-up)."""
    done = sorted(CACHE.glob("img-*/.done"), key=lambda p: p.stat().st_mtime)
    return done[-1].parent if done else None


def preflight() -> str | None:
    """None when this machine can boot the real host; otherwise the reason it cannot."""
    missing = [t for t in REQUIRED_TOOLS if shutil.which(t) is None]
    if missing:
        return f"{', '.join(missing)} not installed (apt-get install qemu-system-x86)"
    free = mem_available_kb()
    if free < MIN_FREE_MEM_KB:
        return f"only {free // 1024} MiB of memory available, the real Xen host needs ~3 GiB"
    if cached_images() is None:
        if os.geteuid() != 0:
            return "no cached images and building them needs root"
        missing = [t for t in BUILD_TOOLS if shutil.which(t) is None]
        if missing or not os.path.exists("/bin/busybox"):
            return (
                f"no cached images in {CACHE} and cannot build them: missing "
                f"{', '.join(missing) or '/bin/busybox'} "
                "(apt-get install debootstrap cpio busybox-static)"
            )
    return None


def build_images(python: str | None = None) -> Path:
    """Run realxen/build.sh (a no-op when the cache is current); return the image folder."""
    env = dict(os.environ, VIRESAD_REALXEN_CACHE=str(CACHE))
    py = python or str(REPO / ".venv" / "bin" / "python")
    if not os.path.exists(py):
        py = shutil.which("python3") or "python3"
    env["VIRESAD_REALXEN_PYTHON"] = py
    proc = subprocess.run(["sh", str(HERE / "build.sh")], capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise HostError(f"realxen/build.sh failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
    return Path(proc.stdout.strip().splitlines()[-1])


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def parse_xentop(text: str) -> list[dict[str, float]]:
    """`xentop -b` output -> one {name: CPU(%)} per frame (names without spaces)."""
    frames: list[dict[str, float]] = []
    for line in text.splitlines():
        f = line.split()
        if not f:
            continue
        if f[0] == "NAME":
            frames.append({})
        elif frames and len(f) >= 4:
            with contextlib.suppress(ValueError):
                frames[-1][f[0]] = float(f[3])
    return frames


def parse_metrics(text: str, family: str) -> dict[str, float]:
    """Prometheus text -> {domain: value} for one `family{domain="..."}` gauge."""
    out = {}
    prefix = family + "{"
    for line in text.splitlines():
        if line.startswith(prefix) and 'domain="' in line:
            labels, value = line.rsplit(" ", 1)
            name = labels.split('domain="', 1)[1].split('"', 1)[0]
            out[name] = float(value)
    return out


class Host:
    """One booted Xen host. Use boot() to get one."""

    def __init__(self, scheduler: str, img: Path, run_dir: Path, port: int):
        self.scheduler = scheduler
        self.sched_command = SCHED_COMMAND[scheduler]
        self.img = img
        self.run_dir = run_dir
        self.share = run_dir / "share"
        self.port = port
        self.boot_seconds = 0.0
        self._daemons: dict[str, int] = {}
        self._recorders: dict[str, int] = {}

    # --- commands in Dom0 --------------------------------------------------------------

    def run(self, cmd: str, timeout: float = 120, check: bool = True) -> Result:
        req = urllib.request.Request(
            f"http://127.0.0.1:{self.port}/run",
            data=cmd.encode(),
            headers={"X-Timeout": str(timeout)},
        )
        with urllib.request.urlopen(req, timeout=timeout + 30) as resp:
            res = json.load(resp)
        result = Result(res["rc"], res["stdout"], res["stderr"])
        if check and result.rc != 0:
            raise HostError(f"Dom0: {cmd!r} -> rc {result.rc}\n{result.stdout}{result.stderr}")
        return result

    def xl(self, *args: str, check: bool = True) -> Result:
        return self.run(" ".join(["/usr/sbin/xl", *args]), check=check)

    def now(self) -> float:
        """Dom0's clock (Unix time). Under a loaded TCG it can lag the host's by minutes:
        the recorder, the daemon and the guests' `t0` all use this one."""
        return float(self.run("date +%s.%N").stdout)

    def sleep(self, seconds: float) -> float:
        """Wait until `seconds` have passed on Dom0's clock; return Dom0's time then."""
        end = self.now() + seconds
        while True:
            t = self.now()
            if t >= end:
                return t
            time.sleep(min(2.0, max(0.2, end - t)))

    def sleep_until(self, dom0_t: float) -> float:
        return self.sleep(max(0.0, dom0_t - self.now()))

    def caps(self) -> dict[str, int]:
        """The caps the hypervisor holds, {name: cap} (0 = no cap)."""
        return parse_caps(self.xl(self.sched_command).stdout)

    def xentop(self, seconds: int = 3) -> list[dict[str, float]]:
        """`xentop -b -d 1` frames over `seconds` seconds, the first (all-zero) frame dropped."""
        out = self.run(f"/usr/sbin/xentop -b -d 1 -i {seconds + 1}", timeout=seconds + 60).stdout
        return parse_xentop(out)[1:]

    def usage(self, seconds: int = 5) -> dict[str, float]:
        """Mean CPU(%) per domain over `seconds` seconds, from xentop."""
        frames = self.xentop(seconds)
        names = set().union(*frames) if frames else set()
        return {n: sum(f.get(n, 0.0) for f in frames) / len(frames) for n in names}

    # --- guests ------------------------------------------------------------------------

    def write_guest_cfg(
        self,
        name: str,
        duty_pct: int,
        step: tuple[int, int] | None = None,
        sched: list[tuple[int, int]] | None = None,
        t0: float | None = None,
        memory_mb: int = 96,
        vcpus: int = 1,
    ) -> str:
        """Write share/guests/NAME.cfg; return its path in Dom0. See create_guest."""
        extra = f"console=hvc0 quiet duty={int(duty_pct)}"
        points = list(sched or []) + ([step] if step else [])
        if points:
            extra += " at=" + ",".join(f"{int(p)}@{int(s)}" for p, s in points)
        if t0 is not None:
            extra += f" t0={int(t0)}"
        cfg = "\n".join(
            [
                f'name = "{name}"',
                'type = "pv"',
                'kernel = "/var/lib/xen/guest/vmlinuz"',
                'ramdisk = "/var/lib/xen/guest/initrd.gz"',
                f'extra = "{extra}"',
                f"memory = {memory_mb}",
                f"vcpus = {vcpus}",
                'on_crash = "destroy"',
                "",
            ]
        )
        path = self.share / "guests" / f"{name}.cfg"
        path.parent.mkdir(exist_ok=True)
        path.write_text(cfg)
        return f"/mnt/host/guests/{name}.cfg"

    def create_guest(
        self,
        name: str,
        duty_pct: int,
        step: tuple[int, int] | None = None,
        sched: list[tuple[int, int]] | None = None,
        t0: float | None = None,
        memory_mb: int = 96,
        vcpus: int = 1,
    ) -> None:
        """A PV guest burning `duty_pct` % of one vCPU; `step=(PCT, SEC)` or
        `sched=[(PCT, SEC), ...]` changes the demand SEC seconds after the guest's boot
        (after Unix time `t0` when given: Xen's wallclock)."""
        self.xl("create", self.write_guest_cfg(name, duty_pct, step, sched, t0, memory_mb, vcpus))

    def create_guests(self, specs: dict[str, dict]) -> None:
        """Several guests, one after the other ({name: create_guest kwargs}): parallel
        `xl create`s contend for xl's lock and one of them can fail."""
        for name, kw in specs.items():
            self.create_guest(name, **kw)

    def destroy(self, name: str) -> None:
        self.xl("destroy", name)

    def domains(self) -> dict[str, int]:
        """{name: domid} from `xl list`."""
        out = self.xl("list").stdout.splitlines()[1:]
        return {line.split()[0]: int(line.split()[1]) for line in out if line.split()}

    def set_cap(self, name: str, cap: int) -> None:
        self.xl(self.sched_command, "-d", name, "-c", str(int(cap)))

    # --- viresad in Dom0 ---------------------------------------------------------------

    def install_viresad(self) -> None:
        """Put this checkout's viresad package and the unpacked wheels on the share."""
        src = self.share / "src"
        if src.exists():
            shutil.rmtree(src)
        shutil.copytree(
            REPO / "viresad", src / "viresad", ignore=shutil.ignore_patterns("__pycache__", "*.pyc")
        )
        pylib = self.share / "pylib"
        if not pylib.exists():
            shutil.copytree(self.img / "pylib", pylib, copy_function=_link_or_copy)
        shutil.copy(HERE / "recorder.py", self.share / "recorder.py")
        if sys.version_info[:2] == (3, 11):  # Dom0 runs Debian 12's 3.11: same .pyc format
            compileall.compile_dir(str(src), quiet=1)

    def start_daemon(self, config_yaml: str, tag: str = "viresad") -> None:
        """Run `python3 -m viresad --config /mnt/host/TAG.yaml` in Dom0 as in production
        (log in share/TAG.log). OPENBLAS_NUM_THREADS=1: numpy's OpenBLAS threads otherwise
        keep Dom0's emulated vCPUs busy and every command in Dom0 slows down several-fold."""
        (self.share / f"{tag}.yaml").write_text(config_yaml)
        res = self.run(
            "cd / && OPENBLAS_NUM_THREADS=1 PYTHONPATH=/mnt/host/src:/mnt/host/pylib "
            "setsid python3 -m viresad "
            f"--config /mnt/host/{tag}.yaml </dev/null >/mnt/host/{tag}.log 2>&1 & echo $!"
        )
        self._daemons[tag] = int(res.stdout.split()[-1])

    def reload_daemon(self, config_yaml: str, tag: str = "viresad") -> None:
        """Replace the daemon's config file (rename: never half-written) and SIGHUP it."""
        tmp = self.share / f".{tag}.yaml.new"
        tmp.write_text(config_yaml)
        os.replace(tmp, self.share / f"{tag}.yaml")
        self.run(f"kill -HUP {self._daemons[tag]}")

    def daemon_alive(self, tag: str = "viresad") -> bool:
        pid = self._daemons.get(tag)
        return pid is not None and self.run(f"kill -0 {pid}", check=False).rc == 0

    def stop_daemon(self, tag: str = "viresad", timeout: float = 30) -> float:
        """SIGTERM and wait for the exit; returns the seconds it took."""
        pid = self._daemons.pop(tag)
        t = time.monotonic()
        self.run(
            f"kill -TERM {pid}; i=0; "
            f"while kill -0 {pid} 2>/dev/null && [ $i -lt {int(timeout * 5)} ];"
            f" do sleep 0.2; i=$((i+1)); done; ! kill -0 {pid} 2>/dev/null",
            timeout=timeout + 30,
        )
        return time.monotonic() - t

    def daemon_log(self, tag: str = "viresad") -> str:
        p = self.share / f"{tag}.log"
        return p.read_text(errors="replace") if p.exists() else ""

    def metrics(self, listen: str = "127.0.0.1:9717") -> str:
        """GET /metrics from inside Dom0 with busybox wget: ~1 s under TCG, where a python3
        one-liner took ~11 s of Dom0's CPU (2026-12-24), and the suite polls it."""
        return self.run(f"busybox wget -q -O - http://{listen}/metrics", timeout=30).stdout

    def start_recorder(self, tag: str = "rec") -> Path:
        """Record xentop CPU(%) once a second, and the caps every recorder.CAPS_EVERY_S, in
        Dom0 into share/TAG.jsonl."""
        out = self.share / f"{tag}.jsonl"
        out.unlink(missing_ok=True)
        res = self.run(
            f"setsid python3 /mnt/host/recorder.py /mnt/host/{tag}.jsonl {self.sched_command}"
            f" </dev/null >/mnt/host/{tag}.err 2>&1 & echo $!"
        )
        self._recorders[tag] = int(res.stdout.split()[-1])
        return out

    def stop_recorder(self, tag: str = "rec") -> list[dict]:
        pid = self._recorders.pop(tag)
        self.run(f"kill {pid}; pkill -P {pid} 2>/dev/null; true")
        return self.recording(tag)

    def recording(self, tag: str = "rec") -> list[dict]:
        p = self.share / f"{tag}.jsonl"
        rows = []
        if p.exists():
            for line in p.read_text().splitlines():
                with contextlib.suppress(ValueError):  # a line being written
                    rows.append(json.loads(line))
        return rows

    # --- power -------------------------------------------------------------------------

    def qemu_pid(self) -> int | None:
        try:
            return int((self.run_dir / "qemu.pid").read_text().split()[0])
        except (OSError, ValueError, IndexError):
            return None

    def poweroff(self, timeout: float = 20) -> None:
        """Power Dom0 off; kill QEMU by its pid file if it is still alive after `timeout`."""
        pid = self.qemu_pid()
        with contextlib.suppress(Exception):
            self.run(
                "sync; (sleep 0.5; busybox poweroff -f) >/dev/null 2>&1 &", timeout=10, check=False
            )
        if pid is None:
            return
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and _alive(pid):
            time.sleep(0.3)
        if _alive(pid):
            os.kill(pid, signal.SIGKILL)

    def __enter__(self) -> Host:
        return self

    def __exit__(self, *exc) -> None:
        self.poweroff()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie of ours is dead too
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(") ", 1)[1][0] != "Z"
    except OSError:
        return False


def _link_or_copy(src: str, dst: str) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def boot(
    scheduler: str = "credit2",
    img: Path | None = None,
    run_dir: Path | None = None,
    qemu_mem_mb: int = 2048,
    dom0_mem: str = "768M",
    timeout: float = 180,
) -> Host:
    """Build (cached) and boot a Xen host with `scheduler` (credit2, Xen's default, or
    credit: `sched=credit`); viresad is on the share. Powers off on any failure."""
    if scheduler not in SCHED_COMMAND:
        raise ValueError(f"scheduler must be one of {sorted(SCHED_COMMAND)}")
    img = img or build_images()
    run_dir = run_dir or CACHE / "runs" / f"{scheduler}-{os.getpid()}"
    if run_dir.exists():
        shutil.rmtree(run_dir)
    (run_dir / "share").mkdir(parents=True)
    host = Host(scheduler, img, run_dir, free_port())
    host.install_viresad()
    env = dict(
        os.environ,
        PORT=str(host.port),
        QEMU_MEM=str(qemu_mem_mb),
        DOM0_MEM=dom0_mem,
        BOOT_TIMEOUT=str(int(timeout)),
    )
    extra = ["sched=credit"] if scheduler == "credit" else []
    t = time.monotonic()
    proc = subprocess.run(
        ["sh", str(HERE / "boot.sh"), str(img), str(run_dir), *extra],
        capture_output=True,
        text=True,
        env=env,
    )
    host.boot_seconds = time.monotonic() - t
    if proc.returncode != 0:
        tail = ""
        log = run_dir / "serial.log"
        if log.exists():
            tail = log.read_text(errors="replace")[-3000:]
        host.poweroff(timeout=1)
        raise HostError(f"boot failed: {proc.stdout}{proc.stderr}\nserial log tail:\n{tail}")
    try:
        got = host.run("/usr/sbin/xl info").stdout
        want = "credit" if scheduler == "credit" else "credit2"
        if f"xen_scheduler          : {want}\n" not in got and f": {want}" not in got:
            raise HostError(f"booted scheduler is not {want}:\n{got}")
    except Exception:
        host.poweroff(timeout=5)
        raise
    return host
