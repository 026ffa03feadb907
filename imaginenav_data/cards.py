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


@contextlib.contextmanager
def atomic_output_dir(out, *, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary sibling folder; on success rename it to ``out``, on error delete it.

    A half-written output never carries the final name. ``out`` must not exist unless
    ``overwrite`` (then the old folder is replaced only once the new one is complete).
    """
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: output already exists (pass --overwrite to replace it)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.partial-{uuid.uuid4().hex[:8]}")
    tmp.mkdir()
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if out.exists():
        old = out.with_name(f".{out.name}.old-{uuid.uuid4().hex[:8]}")
        os.replace(out, old)
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out)


@contextlib.contextmanager
def atomic_output_file(out, *, overwrite: bool = True) -> Iterator[Path]:
    """Yield a temporary path next to ``out``; rename on success, delete on error."""
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: output already exists")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.partial-{uuid.uuid4().hex[:8]}")
    try:
        yield tmp
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    os.replace(tmp, out)
