"""Regular files only: the one check behind the config loader and the trace readers.

Opening a FIFO for reading blocks until a writer comes and a device can be endless, so a
path is refused from its stat before any open; the open is non-blocking and the file is
checked again, so one swapped in between is refused too."""

from __future__ import annotations

import os
import stat
from pathlib import Path

_KINDS = {
    stat.S_IFIFO: "a FIFO",
    stat.S_IFCHR: "a character device",
    stat.S_IFBLK: "a block device",
    stat.S_IFSOCK: "a socket",
    stat.S_IFDIR: "a directory",
}


class NotRegularFile(ValueError):
    """The path is a FIFO, a device, a socket or a directory; the message says which."""


def not_regular(st: os.stat_result) -> str | None:
    """What is wrong with a file of this stat ("is a FIFO, not a regular file"), or None."""
    if stat.S_ISREG(st.st_mode):
        return None
    return f"is {_KINDS.get(stat.S_IFMT(st.st_mode), 'not a file')}, not a regular file"


def check_regular(st: os.stat_result) -> None:
    problem = not_regular(st)
    if problem:
        raise NotRegularFile(problem)


def open_regular(path: str | Path) -> int:
    """A read-only descriptor of a regular file; NotRegularFile otherwise, OSError as open."""
    check_regular(os.stat(path))
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    try:
        check_regular(os.fstat(fd))
    except BaseException:
        os.close(fd)
        raise
    return fd
