"""A full disk: how a daemon recognises one, and how it ends in exit 6, never masked.

A full state directory does not heal by itself, and retrying the write that met it
only meets it again: both daemons stop on it with ``exitcodes.CHECKPOINT_FAILED`` (6),
which the systemd units do not restart, with what is already on disk intact. The
reason label ``disk_full`` is what the server answers a request with when it met the
full disk while serving it (``server/transfers.py``).

The final metrics file is written once a daemon is stopping, in a ``finally``: on a
full disk that write fails too. :func:`exit_after_cleanup` decides what such a failure
does to the exit code, so that it never replaces the error the daemon is stopping on.
"""

from __future__ import annotations

import errno

from dvla.common import exitcodes

REASON = "disk_full"
# ENOSPC: the file system is full; EDQUOT: the user's quota is (the same to an operator).
DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})


def disk_full(err: BaseException | None) -> OSError | None:
    """The ``OSError`` saying the disk is full behind ``err``: ``err`` itself, or what
    it was raised from or while handling (``CheckpointError`` wraps one); else None."""
    seen: set[int] = set()
    while err is not None and id(err) not in seen:
        seen.add(id(err))
        if isinstance(err, OSError) and err.errno in DISK_FULL_ERRNOS:
            return err
        err = err.__cause__ or err.__context__
    return None


def disk_full_message(err: OSError, state_dir: object) -> str:
    """One line for the operator: what was full, and how to carry on."""
    where = f" writing {err.filename}" if err.filename else ""
    return (
        f"the disk of the state directory {state_dir} is full ({err.strerror}{where}); "
        f"what is on disk is intact: free space and restart, it resumes from there"
    )


def exit_after_cleanup(code: int, cleanup_error: OSError | None) -> int:
    """The exit code of a daemon whose run ended with ``code`` (no exception) and whose
    cleanup then failed with ``cleanup_error`` (None: it did not).

    A cleanup error is secondary: it never replaces the code of an error (1, 2, 4, 5, 6).
    A full disk that only the cleanup met still stops a clean end (0, 3) with 6: the
    operator must hear of it, and systemd must not restart into it."""
    if cleanup_error is None or disk_full(cleanup_error) is None:
        return code
    if code in (exitcodes.OK, exitcodes.INTERRUPTED):
        return exitcodes.CHECKPOINT_FAILED
    return code
