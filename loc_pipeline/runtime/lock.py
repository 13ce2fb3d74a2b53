"""One run per output folder: an advisory lock on ``OUTPUTS/.lock``.

Two runs on one ``--outputs`` folder (the same command started twice, or a restarted job while the old
one still runs) would write the same h5 parts and journals. The lock is a ``flock`` on the file, so the
kernel drops it when its process dies in any way, ``kill -9`` included: a later run takes the folder and
resumes. The file holds the holder's pid, host, start time and command, for the refusal message.
"""
from __future__ import annotations

import json
import os
import socket
import sys
import time
from contextlib import contextmanager
from pathlib import Path

from matchers.base import UserError

LOCK_NAME = ".lock"


class FolderInUseError(UserError, RuntimeError):
    """Another live process holds the output folder."""


def _holder(fd: int) -> str:
    try:
        info = json.loads(os.pread(fd, 65536, 0).decode() or "{}")
    except (OSError, ValueError):
        info = {}
    if not info:
        return "another process"
    return (f"pid {info.get('pid')} on {info.get('host')}, started {info.get('started')}: "
            f"{info.get('command', '')}").strip()


@contextmanager
def hold(folder: Path):
    """Hold ``folder`` for this process until the block ends; raise FolderInUseError at once if taken."""
    try:
        import fcntl
    except ImportError:
        yield None
        return
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = _holder(fd)
        os.close(fd)
        raise FolderInUseError(
            f"output folder {folder} is in use by {holder}. Two runs must not write one folder: wait for it "
            f"to end, stop it, or pass another --outputs") from None
    try:
        info = {"pid": os.getpid(), "host": socket.gethostname(),
                "started": time.strftime("%Y-%m-%d %H:%M:%S %Z"), "command": " ".join(sys.argv)}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        yield path
    finally:
        os.ftruncate(fd, 0)
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)
