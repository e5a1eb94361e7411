"""One controller per bus: a serial port is taken exclusively, and a second user is refused.

Two controllers on one bus interleave their goals and collide on the wire, and neither
notices. So the driver takes two locks on the port it opens: an advisory ``flock`` (the lock
pyserial's ``exclusive=True`` and other well-behaved programs take, and the one that names
its holder in ``/proc/locks``) and ``TIOCEXCL`` (the kernel then refuses any further open of
the terminal by an unprivileged process, whether it locks or not; root may still open it,
which is why the advisory lock is checked first).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import termios
from pathlib import Path

PROC_LOCKS = Path("/proc/locks")


class PortInUse(OSError):
    """The serial port is held by another process (or another handle of this one)."""


def lock_holders(path: str, proc_locks: Path = PROC_LOCKS) -> list[int]:
    """PIDs that hold a ``flock`` on the file ``path`` (from ``/proc/locks``); [] if unknown."""
    try:
        st = os.stat(path)
        lines = proc_locks.read_text().splitlines()
    except OSError:
        return []
    holders = []
    for line in lines:
        # "1: FLOCK  ADVISORY  WRITE 1234 00:05:87 0 EOF" (a "->" marks a waiting request)
        fields = line.split()
        if len(fields) < 6 or fields[1] != "FLOCK" or "->" in fields:
            continue
        with contextlib.suppress(ValueError):
            major, minor, inode = fields[5].split(":")
            if (int(inode) == st.st_ino and int(major, 16) == os.major(st.st_dev)
                    and int(minor, 16) == os.minor(st.st_dev)):
                holders.append(int(fields[4]))
    return holders


def lock_port(fd: int, path: str) -> None:
    """Take the port open on ``fd`` exclusively.

    Raises:
        PortInUse: another process (or another open of the port in this one) holds it; the
            message names the port and the holder's PID when the system tells it.
    """
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        pids = lock_holders(path)
        who = (f"process {', '.join(map(str, pids))}" if pids else "another program")
        if os.getpid() in pids:
            who += " (this one: the port is already open in this controller)"
        raise PortInUse(f"serial port {path} is in use by {who}: one controller per bus; "
                        "stop the other one first") from None
    # Not every file supports TIOCEXCL (a plain file in a test); the flock is the main guard.
    with contextlib.suppress(OSError, termios.error):
        fcntl.ioctl(fd, termios.TIOCEXCL)
