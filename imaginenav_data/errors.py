"""User-facing errors: one clear line naming the file and the problem, and a non-zero exit."""

from __future__ import annotations

import contextlib
import sys


class UserError(ValueError):
    """Bad input from the user (file, option, field). The message is printed as one line."""


@contextlib.contextmanager
def cli_errors():
    """Turn expected failures into ``imaginenav: error: ...`` on stderr and exit code 2."""
    from imaginenav_data.schema import TrajectoryError

    try:
        yield
    except (UserError, TrajectoryError, FileExistsError, FileNotFoundError, NotADirectoryError) as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if isinstance(exc, (FileNotFoundError, NotADirectoryError)) and exc.filename and str(exc.filename) not in msg:
            msg = f"{exc.filename}: {msg}"
        print(f"imaginenav: error: {msg}", file=sys.stderr)
        raise SystemExit(2) from None
    except KeyboardInterrupt:
        print("imaginenav: interrupted", file=sys.stderr)
        raise SystemExit(130) from None
