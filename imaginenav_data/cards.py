"""Artifact cards (JSON saying how an artifact was made) and atomic output folders/files."""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import platform
import shutil
import sys
import uuid
from pathlib import Path
from typing import Any, Iterator

from imaginenav_data import __version__
from imaginenav_data.errors import UserError


def _jsonable(obj: Any):
    import numpy as np

    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return obj


def make_card(kind: str, config: dict | None = None, **fields: Any) -> dict:
    """A card dict: what made the artifact (command line, config), toolkit version, when, where."""
    card = {
        "artifact": kind,
        "toolkit": "imaginenav",
        "toolkit_version": __version__,
        "command": " ".join(["imaginenav", *sys.argv[1:]]) if sys.argv else None,
        "config": config or {},
        "created_utc": _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat(),
        "python": platform.python_version(),
    }
    card.update(fields)
    return _jsonable(card)


def write_json(path, obj: Any, *, sort_keys: bool = False) -> Path:
    """Write JSON atomically (temporary file in the same folder, then rename)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    tmp.write_text(json.dumps(_jsonable(obj), indent=2, sort_keys=sort_keys) + "\n")
    os.replace(tmp, path)
    return path


def check_output_not_input(out, inputs, *, option: str = "--out", allow_inside: bool = False) -> None:
    """Refuse an output path that is one of ``inputs``, lies inside one, or contains one.

    Writing there would replace (``--overwrite``) or pollute (a new folder inside an input
    that is searched recursively) the data being read. Paths are compared after resolving
    symlinks; ``None`` inputs are ignored. ``allow_inside``: only refuse the same path or one
    that contains an input (for inputs that are looked up by exact names, never searched).
    Raises :class:`UserError` naming ``out``.
    """
    out_p = Path(out)
    o = out_p.resolve()
    for inp in inputs:
        if inp is None:
            continue
        i = Path(inp).resolve()
        if o == i:
            why = f"is the input {inp} itself"
        elif i in o.parents and not allow_inside:
            why = f"is inside the input {inp}"
        elif o in i.parents:
            why = f"contains the input {inp}"
        else:
            continue
        raise UserError(f"{out_p}: {option} {why}; "
                        f"writing it would replace or change the input (choose another {option})")


def _prepare_parent(out: Path) -> None:
    """Create ``out``'s parent folders, or raise a :class:`UserError` naming the user's path."""
    for anc in [out.parent, *out.parent.parents]:
        if anc.exists() or anc.is_symlink():
            if not anc.is_dir():
                what = "is a file, not a folder" if anc.is_file() else "is not a folder"
                raise UserError(f"{anc}: {what} (cannot create {out} inside it)")
            break
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{out}: cannot create the output here ({_reason(exc)})") from None


def _reason(exc: OSError) -> str:
    from imaginenav_data.errors import os_error_line

    line = os_error_line(exc)
    return line.split(": ", 1)[1] if exc.filename is not None and ": " in line else line


@contextlib.contextmanager
def atomic_output_dir(out, *, overwrite: bool = False, inputs=()) -> Iterator[Path]:
    """Yield a temporary sibling folder; on success rename it to ``out``, on error delete it.

    A half-written output never carries the final name. ``out`` must not exist unless
    ``overwrite`` (then the old folder is replaced only once the new one is complete), and must
    not be, lie inside or contain any of ``inputs`` (:func:`check_output_not_input`). Errors
    name ``out``, never the hidden temporary folder.
    """
    out = Path(out)
    check_output_not_input(out, inputs)
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: is a file, not a folder (the output is a folder)")
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: output already exists (pass --overwrite to replace it)")
    _prepare_parent(out)
    tmp = out.with_name(f".{out.name}.partial-{uuid.uuid4().hex[:8]}")
    try:
        tmp.mkdir()
    except OSError as exc:
        raise UserError(f"{out}: cannot create the output here ({_reason(exc)})") from None
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    try:
        if out.exists():
            old = out.with_name(f".{out.name}.old-{uuid.uuid4().hex[:8]}")
            os.replace(out, old)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise UserError(f"{out}: cannot put the finished output in place ({_reason(exc)})") from None


@contextlib.contextmanager
def atomic_output_file(out, *, overwrite: bool = True, inputs=()) -> Iterator[Path]:
    """Yield a temporary path next to ``out``; rename on success, delete on error.

    ``inputs``: paths that ``out`` must not be, lie inside or contain. Errors name ``out``.
    """
    out = Path(out)
    check_output_not_input(out, inputs)
    if out.is_dir():
        raise UserError(f"{out}: is a folder, not a file")
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: output already exists (pass --overwrite to replace it)")
    if out.is_dir():
        raise UserError(f"{out}: is a folder, not a file")
    _prepare_parent(out)
    tmp = out.with_name(f".{out.name}.partial-{uuid.uuid4().hex[:8]}")
    try:
        yield tmp
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    try:
        os.replace(tmp, out)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise UserError(f"{out}: cannot write the output ({_reason(exc)})") from None
