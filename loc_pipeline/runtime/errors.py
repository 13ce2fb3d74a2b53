"""How the CLIs end on an error: a :class:`~matchers.base.UserError` is one ``error:`` line and exit status 2.

The project's error classes all subclass ``UserError`` (``git grep -n "class .*Error"``): bad input, missing
weights or data, a busy output folder, a full disk. An ``OSError`` for a full disk raised outside the
project's writers (ENOSPC, EDQUOT) counts as one too. Every other exception is a bug and propagates with its
traceback (a non-zero exit other than 2). ``--verbose`` re-raises a user error as well, for its traceback.
"""
from __future__ import annotations

import sys
from typing import Callable

from matchers.base import USER_ERROR_EXIT, UserError

from ..formats.io import DISK_FULL_ERRNOS, disk_full_error


def exit_status(job: Callable[[], object], verbose: bool = False) -> int:
    """Run ``job``; 0 when it returns, ``USER_ERROR_EXIT`` after printing a user error's message."""
    try:
        job()
    except (UserError, OSError) as err:
        if not isinstance(err, UserError):
            if err.errno not in DISK_FULL_ERRNOS:
                raise
            err = disk_full_error(err.filename, err)
        print(f"error: {err}", file=sys.stderr)
        if verbose:
            raise
        return USER_ERROR_EXIT
    return 0
