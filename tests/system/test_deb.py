"""The Debian package (debian/, packaging/build-deb.sh) installed in a clean Debian 12 chroot.

Run with `pytest -m deb tests/system/test_deb.py -rs` (.ci/run's Debian-package stage): root,
debootstrap and Debian's mirror (the first one this machine's apt sources name). The package is
built from a snapshot of the working tree taken once (the files build-deb.sh would take), and
every file a test compares with the package, the unit tests run in the chroot among them, comes
from that same snapshot, not from a tree that may have changed during the build. The chroot is
a fresh copy of a cached `debootstrap --variant=minbase bookworm` ($VIRESAD_DEB_CACHE, default
/var/cache/viresad-test/deb: rootfs-KEY.tar, plus the .debs apt downloaded, so a warm run needs
no network), and `apt-get install ./viresad_*.deb` resolves the dependencies from Debian 12's
archive as on a Dom0. Skips with the reason where any of that is missing.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
import shutil
import signal
import socket
import subprocess
import time
import tomllib
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml
from support.paths import REPO

pytestmark = pytest.mark.deb

SUITE = "bookworm"
CACHE = Path(os.environ.get("VIRESAD_DEB_CACHE", "/var/cache/viresad-test/deb"))
CHROOT_ENV = {
    "PATH": "/usr/sbin:/usr/bin:/sbin:/bin",
    "LC_ALL": "C",
    "HOME": "/root",
    "DEBIAN_FRONTEND": "noninteractive",
}
TOOLS = ("debootstrap", "chroot", "dpkg-query", "mount", "umount", "tar")
# Bump when the base image's recipe changes: part of the cache key.
RECIPE = "minbase-1"
DEPENDENCIES = ("python3-numpy", "python3-psutil", "python3-yaml", "python3-prometheus-client")


@pytest.fixture(scope="module", autouse=True)
def _selected(request):
    if "deb" not in (request.config.getoption("markexpr") or ""):
        pytest.skip("the Debian-package test runs with `pytest -m deb` (.ci/run's stage)")


def unavailable_reason() -> str | None:
    if os.geteuid() != 0:
        return "needs root (debootstrap, chroot, dpkg inside the chroot)"
    missing = [t for t in TOOLS if shutil.which(t) is None]
    if missing:
        return f"{', '.join(missing)} not installed (apt-get install debootstrap)"
    return None


def mirror() -> str:
    """The Debian mirror this machine's apt uses (as realxen/build.sh picks it)."""
    for sources in sorted(Path("/etc/apt/sources.list.d").glob("*.sources")):
        for line in sources.read_text().splitlines():
            if line.startswith("URIs:") and "security" not in line:
                return line.split()[1]
    with contextlib.suppress(OSError):
        for line in Path("/etc/apt/sources.list").read_text().splitlines():
            if line.startswith("deb ") and "security" not in line:
                return line.split()[1]
    return "http://deb.debian.org/debian"


def run(args: list[str], timeout_s: float, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(args, capture_output=True, text=True, timeout=timeout_s, **kw)


@contextlib.contextmanager
def cache_lock() -> Iterator[None]:
    CACHE.mkdir(parents=True, exist_ok=True)
    with open(CACHE / ".lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        yield


def base_rootfs() -> Path:
    """The cached minbase tarball, debootstrapped on a miss (~30 s; skip if that fails)."""
    version = run([shutil.which("dpkg-query"), "-W", "-f", "${Version}", "debootstrap"], 30).stdout
    key = hashlib.sha256(f"{SUITE} {mirror()} {version} {RECIPE}".encode()).hexdigest()[:16]
    tar = CACHE / f"rootfs-{key}.tar"
    with cache_lock():
        if tar.exists():
            return tar
        work = CACHE / f"debootstrap-{os.getpid()}"
        shutil.rmtree(work, ignore_errors=True)
        done = run(
            [shutil.which("debootstrap"), "--variant=minbase", SUITE, str(work), mirror()], 900
        )
        if done.returncode != 0:
            shutil.rmtree(work, ignore_errors=True)
            pytest.skip(
                f"debootstrap {SUITE} from {mirror()} failed: {(done.stdout + done.stderr)[-400:]}"
            )
        packed = run([shutil.which("tar"), "-C", str(work), "-cf", f"{tar}.tmp", "."], 600)
        assert packed.returncode == 0, packed.stderr
        os.replace(f"{tar}.tmp", tar)
        shutil.rmtree(work)
        return tar


def snapshot(dest: Path) -> Path:
    """A copy of the working tree in `dest`: its tracked and untracked-but-not-ignored files
    (build-deb.sh's choice; a deleted file is skipped), or, without git, all but the build
    debris."""
    git = shutil.which("git")
    if (REPO / ".git").exists() and git is not None:
        listed = run(
            [git, "-C", str(REPO), "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
            60,
        )
        assert listed.returncode == 0, listed.stderr
        for name in filter(None, listed.stdout.split("\0")):
            source = REPO / name
            if source.is_file() or source.is_symlink():
                (dest / name).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(source, dest / name, follow_symlinks=False)
        return dest
    debris = (".git", ".venv", "dist", "build", "*.egg-info", "__pycache__")
    shutil.copytree(REPO, dest, symlinks=True, ignore=shutil.ignore_patterns(*debris))
    return dest


@dataclass(frozen=True)
class Chroot:
    root: Path
    deb: Path
    simulated: str  # `apt-get install -s ./viresad.deb` with Recommends, before the install
    src: Path  # the snapshot of the tree the package was built from

    def run(self, *args: str, timeout_s: float = 120) -> subprocess.CompletedProcess:
        return run([shutil.which("chroot"), str(self.root), *args], timeout_s, env=CHROOT_ENV)

    def ok(self, *args: str, timeout_s: float = 120) -> str:
        done = self.run(*args, timeout_s=timeout_s)
        assert done.returncode == 0, f"{args}: {done.returncode}\n{done.stdout}\n{done.stderr}"
        return done.stdout

    def path(self, inside: str) -> Path:
        return self.root / inside.lstrip("/")


def apt_install(ch: Chroot, *packages: str) -> subprocess.CompletedProcess:
    args = ("apt-get", "install", "-y", "-q", "--no-install-recommends", *packages)
    done = ch.run(*args, timeout_s=600)
    if done.returncode != 0:  # the cached lists predate a point release: refresh, retry
        ch.run("apt-get", "update", "-q", timeout_s=300)
        done = ch.run(*args, timeout_s=600)
    for fetched in ch.path("/var/cache/apt/archives").glob("*.deb"):  # the next run's cache
        if not (CACHE / "archives" / fetched.name).exists():
            shutil.copy(fetched, CACHE / "archives")
    return done


@pytest.fixture(scope="module")
def chroot(tmp_path_factory) -> Iterator[Chroot]:
    reason = unavailable_reason()
    if reason:
        pytest.skip(f"Debian package test unavailable: {reason}")
    out = tmp_path_factory.mktemp("deb")
    src = snapshot(tmp_path_factory.mktemp("tree") / "viresad")
    built = run([str(src / "packaging" / "build-deb.sh"), str(out)], 900)
    if built.returncode == 3:
        pytest.skip(f"cannot build the package: {built.stderr.strip()}")
    assert built.returncode == 0, built.stderr
    deb = Path(built.stdout.strip().splitlines()[-1])

    root = tmp_path_factory.mktemp("chroot")
    unpacked = run([shutil.which("tar"), "-C", str(root), "-xf", str(base_rootfs())], 600)
    assert unpacked.returncode == 0, unpacked.stderr
    shutil.copy("/etc/resolv.conf", root / "etc" / "resolv.conf")
    (CACHE / "archives").mkdir(parents=True, exist_ok=True)
    for cached in (CACHE / "archives").glob("*.deb"):
        shutil.copy(cached, root / "var" / "cache" / "apt" / "archives")
    shutil.copy(deb, root / "tmp" / deb.name)
    proc = root / "proc"
    mounted = run([shutil.which("mount"), "-t", "proc", "proc", str(proc)], 30).returncode == 0
    ch = Chroot(root, deb, simulated="", src=src)
    try:
        sim = ch.run("apt-get", "install", "-s", f"/tmp/{deb.name}")
        ch = Chroot(root, deb, simulated=sim.stdout + sim.stderr, src=src)
        done = apt_install(ch, f"/tmp/{deb.name}")
        assert done.returncode == 0, f"apt-get install failed:\n{done.stdout}\n{done.stderr}"
        yield ch
    finally:
        if mounted and run([shutil.which("umount"), str(proc)], 30).returncode != 0:
            pytest.fail(f"could not unmount {proc}; left {root} in place")
        shutil.rmtree(root)


def test_dependencies_are_debian12s(chroot):
    """apt resolved every Depends from Debian 12's archive; the Recommends is installable."""
    versions = dict(
        line.split("\t")
        for line in chroot.ok(
            "dpkg-query", "-W", "-f", "${Package}\t${Version}\n", *DEPENDENCIES
        ).splitlines()
    )
    assert set(versions) == set(DEPENDENCIES)
    assert versions["python3-prometheus-client"].startswith("0.16"), versions
    assert versions["python3-numpy"].startswith("1:1.24"), versions
    status = chroot.ok("dpkg-query", "-W", "-f", "${Status} ${Version}", "viresad")
    version = tomllib.loads((chroot.src / "pyproject.toml").read_text())["project"]["version"]
    assert status == f"install ok installed {version}"
    # xen-utils is virtual; on Debian 12 apt picks xen-utils-4.17 for it
    assert "Inst xen-utils-4.17 " in chroot.simulated, chroot.simulated[-2000:]


def test_check_accepts_the_packaged_config(chroot):
    done = chroot.run("/usr/bin/viresad", "--config", "/etc/viresad/host.yaml", "--check")
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "/etc/viresad/host.yaml: configuration is valid"
    # no xen-utils in this chroot: the host problems are warnings, never errors
    assert all(line.startswith("viresad: warning:") for line in done.stderr.splitlines())


def test_files_and_conffile(chroot):
    listed = set(chroot.ok("dpkg", "-L", "viresad").split())
    assert {"/usr/bin/viresad", "/etc/viresad/host.yaml"} <= listed
    assert listed & {
        "/lib/systemd/system/viresad.service",
        "/usr/lib/systemd/system/viresad.service",
    }
    assert os.access(chroot.path("/usr/bin/viresad"), os.X_OK)
    assert chroot.path("/usr/bin/viresad").read_text().startswith("#!/usr/bin/python3\n")
    conffiles = chroot.ok("dpkg-query", "--control-show", "viresad", "conffiles").split()
    assert conffiles == ["/etc/viresad/host.yaml"]
    # the package's config is config/host.yaml in dry run, nothing else changed
    packaged = yaml.safe_load(chroot.path("/etc/viresad/host.yaml").read_text())
    shipped = yaml.safe_load((chroot.src / "config" / "host.yaml").read_text())
    assert packaged["dry_run"] is True and packaged["backend"] == "xen"
    assert packaged == {**shipped, "dry_run": True}


def test_unit_installed_and_enabled(chroot):
    unit = next(
        p
        for p in (
            chroot.path("/lib/systemd/system/viresad.service"),
            chroot.path("/usr/lib/systemd/system/viresad.service"),
        )
        if p.exists()
    )
    source = (chroot.src / "systemd" / "viresad.service").read_text().splitlines()
    installed = unit.read_text().splitlines()
    changed = [(a, b) for a, b in zip(source, installed, strict=True) if a != b]
    assert changed == [
        (
            "ExecStart=/usr/local/bin/viresad --config /etc/viresad/host.yaml",
            "ExecStart=/usr/bin/viresad --config /etc/viresad/host.yaml",
        )
    ]
    assert "ConditionPathExists=/proc/xen/capabilities" in installed
    # enabled by deb-systemd-helper (started at install only where systemd runs, on a Dom0)
    wants = chroot.path("/etc/systemd/system/multi-user.target.wants/viresad.service")
    assert os.readlink(wants) == "/" + str(unit.relative_to(chroot.root))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_daemon_runs_on_debian12_libraries(chroot):
    """The packaged daemon on Debian 12's numpy, psutil, yaml and prometheus-client 0.16:
    the simulated host (config/demo.yaml) for a few intervals, /metrics scraped, SIGTERM."""
    if not chroot.path("/proc/self").exists():
        pytest.skip("/proc could not be mounted in the chroot (psutil needs it)")
    port = free_port()
    demo = (chroot.src / "config" / "demo.yaml").read_text()
    demo = demo.replace("127.0.0.1:9717", f"127.0.0.1:{port}")
    assert f":{port}" in demo
    chroot.path("/tmp/demo.yaml").write_text(demo)
    daemon = subprocess.Popen(
        [
            shutil.which("chroot"),
            str(chroot.root),
            "/usr/bin/viresad",
            "--config",
            "/tmp/demo.yaml",
        ],
        env=CHROOT_ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    body = ""
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and daemon.poll() is None:
            with contextlib.suppress(OSError):
                url = f"http://127.0.0.1:{port}/metrics"
                with urllib.request.urlopen(url, timeout=5) as resp:
                    body = resp.read().decode()
                if 'viresad_domain_cap_cpus{domain="web"}' in body:
                    break
            time.sleep(0.5)
    finally:
        if daemon.poll() is None:
            daemon.send_signal(signal.SIGTERM)
        log, _ = daemon.communicate(timeout=30)
    assert 'viresad_domain_cap_cpus{domain="web"}' in body, log
    assert daemon.returncode == 0, log
    assert "_created" not in body  # the switch that prometheus-client 0.16 has no function for


def test_unit_tests_pass_on_debian12_libraries(chroot):
    """tests/unit against the installed package on Debian 12's numpy 1.24, prometheus-client
    0.16, psutil 5.9, yaml 6.0, with Debian's pytest and hypothesis. Not test_architecture.py:
    ruff and import-linter are development tools, not Debian 12 packages."""
    fetched = apt_install(chroot, "python3-pytest", "python3-hypothesis")
    assert fetched.returncode == 0, fetched.stdout + fetched.stderr
    src = chroot.path("/tmp/src")
    skip = {".git", ".venv", "dist", "build", "viresad", "viresad.egg-info"}
    for item in chroot.src.iterdir():  # the tests of the tree the package was built from
        if item.name not in skip and item.is_dir():
            shutil.copytree(item, src / item.name, ignore=shutil.ignore_patterns("__pycache__"))
        elif item.is_file():
            shutil.copy(item, src / item.name)
    where = chroot.ok(
        "/usr/bin/env", "-C", "/tmp/src", "python3", "-c", "import viresad as v; print(v.__file__)"
    )
    assert where.strip() == "/usr/lib/python3/dist-packages/viresad/__init__.py"
    done = chroot.run(
        "/usr/bin/env",
        "-C",
        "/tmp/src",
        "python3",
        "-m",
        "pytest",
        "-q",
        "-p",
        "no:cacheprovider",
        "tests/unit",
        "--ignore=tests/unit/test_architecture.py",
        timeout_s=900,
    )
    assert done.returncode == 0, done.stdout[-6000:] + done.stderr[-2000:]


def test_conffile_kept_on_reinstall_removed_on_purge(chroot):
    """Runs last: dpkg keeps an operator's edit of the conffile, purge removes everything."""
    conf = chroot.path("/etc/viresad/host.yaml")
    conf.write_text(conf.read_text().replace("dry_run: true ", "dry_run: false"))
    chroot.ok("dpkg", "-i", f"/tmp/{chroot.deb.name}")
    assert "dry_run: false" in conf.read_text()
    state = chroot.path("/var/lib/viresad/state.json")  # systemd creates the folder on a Dom0
    state.parent.mkdir(mode=0o700)
    state.write_text("{}")
    chroot.ok("apt-get", "purge", "-y", "-q", "viresad")
    assert not conf.exists()
    assert not state.parent.exists()
    assert not chroot.path("/usr/bin/viresad").exists()
    assert not chroot.path("/etc/systemd/system/multi-user.target.wants/viresad.service").exists()
