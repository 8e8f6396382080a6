"""What an operator had before viresad touched a cap, kept on disk so a crash cannot lose it.

One small JSON file (`state_file`, /var/lib/viresad/state.json by default: systemd's
`StateDirectory=viresad`) lists, per domain instance (name and domid, in one boot of the
host), the cap found before viresad first wrote it (`original_pct`, None when it could not
be read: restore then removes the cap) and whether viresad may have written one since
(`written`; an entry is saved *before* the first write, so a crash mid-write is covered).
A second instance after kill -9 reads it and restores those originals, not the first
instance's writes.

Writes are atomic: a temp file in the same directory, fsync, os.replace, fsync of the
directory. A file that is not ours (bad JSON, another schema or version, another host or
backend, too large) is reported, renamed aside (`state.json.corrupt-<UTC time>`) and never
trusted; that is never fatal. Entries of another boot are dropped: a reboot re-creates every
domain, so no cap of theirs is left to restore. Only domain ids that mean the same thing
across processes identify an instance: Xen's do; the cgroup and fake backends number their
domains in order of discovery, which matches across restarts while the set of domains does.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import socket
import threading
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from viresad.backends.base import DomainRef

log = logging.getLogger(__name__)

SCHEMA = "viresad-state"
VERSION = 1
MAX_BYTES = 8 << 20  # far above 100 000 domains' entries; bigger is not ours
_MACHINE_ID = ("/etc/machine-id", "/var/lib/dbus/machine-id")
_BOOT_ID = "/proc/sys/kernel/random/boot_id"


@dataclass(frozen=True)
class Entry:
    """One domain instance's cap before viresad, and whether viresad may have written it."""

    name: str
    domid: int
    original_pct: int | None  # 0 = uncapped; None = unknown (restore removes the cap)
    written: bool

    @property
    def ref(self) -> DomainRef:
        return DomainRef(self.name, self.domid)


@dataclass(frozen=True)
class Identity:
    """Whose state a file is: this host (machine id, else host name), boot and backend."""

    machine_id: str
    hostname: str
    boot_id: str
    backend: str

    @classmethod
    def here(cls, backend: str) -> Identity:
        return cls(
            _first_line(_MACHINE_ID), socket.gethostname(), _first_line((_BOOT_ID,)), backend
        )

    def foreign(self, other: Identity) -> str | None:
        """Why a file written as `other` is not this host's, or None when it is."""
        if self.backend != other.backend:
            return f"written for backend {other.backend!r}, not {self.backend!r}"
        if self.machine_id and other.machine_id:
            if self.machine_id != other.machine_id:
                return f"written on machine {other.machine_id!r} ({other.hostname})"
        elif self.hostname != other.hostname:
            return f"written on host {other.hostname!r}"
        return None


def _first_line(paths: Iterable[str]) -> str:
    for path in paths:
        try:
            with open(path, encoding="ascii", errors="replace") as fh:
                text = fh.readline(256).strip()
        except OSError:
            continue
        if text:
            return text
    return ""


class StateError(Exception):
    """A state file that is not a valid one of ours (the message says why)."""


class StateLocked(Exception):
    """Another live viresad holds the state file's lock (flock ends with its process): a
    second controller would fight it over every cap, so the daemon does not start."""


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def parse(text: str) -> tuple[Identity, dict[DomainRef, Entry]]:
    """The identity and entries of a state file's text; StateError when it is not ours."""
    try:
        doc = json.loads(text)
    except (ValueError, RecursionError) as exc:
        raise StateError(f"not JSON: {exc}") from None
    if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
        raise StateError(f"not a {SCHEMA} file")
    if doc.get("version") != VERSION:
        raise StateError(f"version {doc.get('version')!r}, this viresad reads {VERSION}")
    ident = doc.get("identity")
    keys = ("machine_id", "hostname", "boot_id", "backend")
    if not isinstance(ident, dict) or not all(isinstance(ident.get(k), str) for k in keys):
        raise StateError("identity: missing or not strings")
    domains = doc.get("domains")
    if not isinstance(domains, list):
        raise StateError("domains: not a list")
    entries: dict[DomainRef, Entry] = {}
    for i, raw in enumerate(domains):
        ok = (
            isinstance(raw, dict)
            and set(raw) == {"name", "domid", "original_pct", "written"}
            and isinstance(raw["name"], str)
            and raw["name"]
            and _is_int(raw["domid"])
            and raw["domid"] >= 0
            and (raw["original_pct"] is None or _is_int(raw["original_pct"]))
            and (raw["original_pct"] is None or raw["original_pct"] >= 0)
            and isinstance(raw["written"], bool)
        )
        if not ok:
            raise StateError(f"domains[{i}]: not a valid entry: {str(raw)[:200]}")
        entry = Entry(**raw)
        if entry.ref in entries:
            raise StateError(f"domains[{i}]: {entry.name!r} domid {entry.domid} listed twice")
        entries[entry.ref] = entry
    return Identity(**{k: ident[k] for k in keys}), entries


def render(identity: Identity, entries: Iterable[Entry]) -> str:
    doc = {
        "schema": SCHEMA,
        "version": VERSION,
        "identity": asdict(identity),
        "saved_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "domains": [asdict(e) for e in sorted(entries, key=lambda e: (e.name, e.domid))],
    }
    # ASCII: a name read with surrogateescape (a non-UTF-8 byte) has no UTF-8 encoding, but
    # a \udcXX escape, which json.loads gives back as the same name.
    return json.dumps(doc, indent=1, ensure_ascii=True) + "\n"


def write_atomic(path: Path, text: str) -> None:
    """Replace `path` by `text` so that a crash at any point leaves the old or the new file."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{threading.get_ident()}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o600)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    dfd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    try:
        os.fsync(dfd)  # the rename itself survives a power cut
    finally:
        os.close(dfd)


class StateStore:
    """The state file of one host and backend: its entries in memory, saved when they change.

    Thread-safe (the control loop and on_exit's writers share it). Every file error is
    logged and the store goes on in memory: a full disk never stops control.
    """

    def __init__(self, path: Path | None, identity: Identity) -> None:
        self.path = path  # None: in memory only (state_file: "")
        self.identity = identity
        self._entries: dict[DomainRef, Entry] = {}
        self._lock = threading.Lock()
        self._lock_fd: int | None = None
        self._on_disk: dict[DomainRef, Entry] | None = None  # to skip identical saves

    # ------------------------------------------------------------------ file

    @classmethod
    def open(cls, path: str | Path | None, identity: Identity) -> StateStore:
        """The store at `path` with what a valid file holds; a bad one is set aside."""
        store = cls(Path(path) if path else None, identity)
        store.load()
        return store

    def load(self) -> str | None:
        """Read the file; returns why it was not used (unreadable, set aside), else None."""
        if self.path is None:
            return None
        for tmp in self.path.parent.glob(f".{self.path.name}.tmp-*"):  # a save killed midway
            try:
                tmp.unlink(missing_ok=True)
            except OSError as exc:  # not ours to remove (a directory, no permission)
                log.warning("state file %s: cannot remove %s: %s", self.path, tmp, exc)
        try:
            with open(self.path, "rb") as fh:
                data = fh.read(MAX_BYTES + 1)
        except FileNotFoundError:
            return None
        except OSError as exc:
            log.error(
                "state file %s: cannot read: %s (kept in memory only: a save must not replace "
                "a file that may hold originals; a crash now loses the caps found)",
                self.path,
                exc,
            )
            self.path = None
            return f"cannot read: {exc}"
        try:
            if len(data) > MAX_BYTES:
                raise StateError(f"larger than {MAX_BYTES} bytes")
            ident, entries = parse(data.decode("utf-8"))
            why = self.identity.foreign(ident)
            if why is not None:
                raise StateError(f"not this host's: {why}")
        except (StateError, UnicodeDecodeError) as exc:
            aside = self.set_aside()
            log.error(
                "state file %s is not trusted (%s): %s; starting without it",
                self.path,
                exc,
                f"renamed to {aside}" if aside else "could not rename it",
            )
            return f"not trusted ({exc})"
        same_boot = ident.boot_id == self.identity.boot_id
        if not same_boot and entries:
            log.info(
                "state file %s: %d domain(s) of a previous boot dropped (the reboot re-created "
                "them: no cap of theirs is left to restore)",
                self.path,
                len(entries),
            )
            entries = {}
        with self._lock:
            self._entries = entries
            self._on_disk = dict(entries) if same_boot else None
        if entries:
            log.info(
                "state file %s: %d domain(s) with the caps found before viresad",
                self.path,
                len(entries),
            )
        return None

    def set_aside(self) -> Path | None:
        assert self.path is not None
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        aside = self.path.with_name(f"{self.path.name}.corrupt-{stamp}")
        try:
            os.replace(self.path, aside)
        except OSError as exc:
            log.error("state file %s: cannot rename aside: %s", self.path, exc)
            return None
        return aside

    def lock(self) -> bool:
        """Take the state file's lock (held until the process ends); False when another
        viresad holds it."""
        if self.path is None:
            return True
        lock_path = self.path.with_name(self.path.name + ".lock")
        fd = os.open(lock_path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            return False
        self._lock_fd = fd
        try:  # who holds it, for the message of the one refused
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        except OSError:
            pass
        return True

    def lock_holder(self) -> str:
        """The pid written in the lock file by the process holding it ("" when unknown)."""
        if self.path is None:
            return ""
        try:
            text = self.path.with_name(self.path.name + ".lock").read_text("ascii", "replace")
        except OSError:
            return ""
        return text.strip()[:20]

    def save(self) -> bool:
        """Write the entries if they changed since the last save. False on a file error."""
        with self._lock:
            if self.path is None or self._on_disk == self._entries:
                return True
            try:
                write_atomic(self.path, render(self.identity, self._entries.values()))
            except (OSError, ValueError) as exc:  # ValueError: what cannot be rendered
                log.error("state file %s: cannot write: %s", self.path, exc)
                return False
            self._on_disk = dict(self._entries)
            return True

    # ------------------------------------------------------------------ entries

    def entries(self) -> dict[DomainRef, Entry]:
        with self._lock:
            return dict(self._entries)

    def get(self, ref: DomainRef) -> Entry | None:
        with self._lock:
            return self._entries.get(ref)

    def put(self, entries: Iterable[Entry]) -> None:
        with self._lock:
            self._entries.update((e.ref, e) for e in entries)

    def drop(self, refs: Iterable[DomainRef]) -> None:
        with self._lock:
            for ref in refs:
                self._entries.pop(ref, None)

    def mark_unwritten(self, ref: DomainRef, original_pct: int) -> None:
        """An operator's cap that wins: it becomes the original, viresad's write is gone."""
        with self._lock:
            entry = self._entries.get(ref)
            if entry is not None:
                self._entries[ref] = replace(entry, original_pct=original_pct, written=False)


def in_memory(backend: str) -> StateStore:
    """A store that keeps its entries in memory only (`state_file: ""`, tests)."""
    return StateStore(None, Identity.here(backend))


def for_daemon(state_file: str, backend: str) -> StateStore:
    """The daemon's store: the file locked and read, else (no directory, cannot lock,
    unreadable) in memory with the reason logged. Raises StateLocked when another viresad
    holds the lock, and nothing else."""
    identity = Identity.here(backend)
    if not state_file:
        return StateStore(None, identity)
    path = Path(state_file)
    if not path.parent.is_dir():
        log.warning(
            "state directory %s does not exist (the unit's StateDirectory=viresad creates it): "
            "the caps found before viresad are kept in memory only, a crash loses them",
            path.parent,
        )
        return StateStore(None, identity)
    store = StateStore(path, identity)
    try:
        locked = store.lock()
    except OSError as exc:
        log.error("state file %s: cannot lock: %s (kept in memory only)", path, exc)
        return StateStore(None, identity)
    if not locked:
        holder = store.lock_holder()
        raise StateLocked(
            f"state file {path} is locked by another viresad process"
            + (f" (pid {holder})" if holder else "")
            + ": two would fight over the caps; stop it first"
        )
    try:
        store.load()
    except Exception:  # load handles what it expects; anything else must not stop control
        log.exception("state file %s: cannot load (kept in memory only)", path)
        store.path = None
    return store
