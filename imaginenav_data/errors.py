"""User-facing errors: one clear line naming the file and the problem, and a non-zero exit."""

from __future__ import annotations

import contextlib
import errno
import sys


class UserError(ValueError):
    """Bad input from the user (file, option, field). The message is printed as one line."""


def first_line(exc: BaseException) -> str:
    """The first non-empty line of an exception's message (its type name when it has none)."""
    s = str(exc).strip()
    return s.splitlines()[0].strip() if s else type(exc).__name__


# errno -> short, plain wording (the default is the OS's own strerror)
_OS_WORDING = {
    errno.ENOENT: "no such file or folder",
    errno.EEXIST: "already exists",
    errno.ENOTDIR: "is a file, not a folder",
    errno.EISDIR: "is a folder, not a file",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
    errno.EROFS: "read-only file system",
    errno.ENOSPC: "no space left on the device",
}


def os_error_line(exc: OSError) -> str:
    """``<file>: <problem>`` for an OSError (``[Errno 2] No such file ...`` → ``<file>: no such file or folder``)."""
    if exc.errno is None or exc.filename is None:
        return first_line(exc)
    what = _OS_WORDING.get(exc.errno) or (exc.strerror or first_line(exc)).lower()
    return f"{exc.filename}: {what}"


@contextlib.contextmanager
def cli_errors():
    """Turn expected failures into ``imaginenav: error: ...`` on stderr and exit code 2.

    Expected failures: :class:`UserError`, ``TrajectoryError`` and OS errors about a named file
    (missing, exists, not a folder, permission denied, ...). Anything else is a bug and keeps
    its traceback.
    """
    from imaginenav_data.schema import TrajectoryError

    try:
        yield
    except (UserError, TrajectoryError) as exc:
        _fail(first_line(exc))
    except OSError as exc:
        if exc.errno is not None and exc.filename is not None:
            _fail(os_error_line(exc))
        if isinstance(exc, (FileExistsError, FileNotFoundError, NotADirectoryError)):
            _fail(first_line(exc))  # ours: FileExistsError("OUT: output already exists ...")
        raise
    except KeyboardInterrupt:
        print("imaginenav: interrupted", file=sys.stderr)
        raise SystemExit(130) from None


def _fail(msg: str):
    print(f"imaginenav: error: {msg}", file=sys.stderr)
    raise SystemExit(2) from None
