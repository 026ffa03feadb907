"""What made a result: the toolkit's version, a digest of its code and the SHA-256 of the files a run reads.

A run folder's options digest (:meth:`imaginenav_eval.evaluation.run_config.RunOptions.digest`) says *which* run it
holds; it does not change when the code or a checkpoint does. This module records the rest, so that
a resume (``imaginenav eval``), an ablation's ``--reuse`` and the quickstart's and horizon study's
stage reuse can tell results the current code and checkpoints made from older ones:

* ``toolkit_version`` — ``imaginenav_data.__version__`` (0.1.0 for a long time: on its own it would
  not catch a code change);
* ``code_digest`` — SHA-256 over the source files (``*.py`` and the VLM prompt templates ``*.txt``)
  of the ``imaginenav_data``, ``imaginenav_train`` and ``imaginenav_eval`` packages (the CLI included),
  by relative path and contents, in sorted order (``__pycache__`` left out). Any edit of the toolkit
  changes it, a docstring included: a result is "made by this code" only if it was;
* ``inputs`` — for every file the options name (``--w2i``, ``--pointnav``, ``--perception``, ``--matcher``, a
  weights path given as ``--memory-encoder``, the module behind a ``module:callable`` ``--nvs`` plugin, a
  ``--vlm-prompt`` template): the file actually read (a checkpoint run folder resolves to its ``best`` / ``last``
  ``.safetensors``) and its SHA-256, and for a checkpoint also the SHA-256 of its ``.json`` config
  (the model is built from it).

File hashes are cached per process by (path, inode, size, mtime, ctime), so checking many rows
against the same checkpoint reads it once.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

PACKAGES = ("imaginenav_data", "imaginenav_train", "imaginenav_eval")
CODE_SUFFIXES = (".py", ".txt")

_FILE_CACHE: dict[tuple, str] = {}
_CODE: str | None = None


def file_sha256(path) -> str | None:
    """SHA-256 of a file (None when it is missing), cached by (path, inode, size, mtime_ns, ctime_ns)."""
    p = Path(path)
    try:
        st = p.stat()
    except OSError:
        return None
    if not p.is_file():
        return None
    key = (str(p.resolve()), st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)
    got = _FILE_CACHE.get(key)
    if got is None:
        h = hashlib.sha256()
        with open(p, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
        got = _FILE_CACHE[key] = h.hexdigest()
    return got


def tree_fingerprint(path) -> str | None:
    """A cheap fingerprint of a data folder (or file) too large to hash: SHA-256 over the sorted
    (relative path, size, mtime_ns) of its files. A recollection changes it; so does a copy that
    does not keep the times (which only costs a redo)."""
    p = Path(path)
    if not p.exists():
        return None
    files = [p] if p.is_file() else sorted(f for f in p.rglob("*") if f.is_file())
    h = hashlib.sha256()
    for f in files:
        st = f.stat()
        rel = f.name if f == p else f.relative_to(p).as_posix()
        h.update(f"{rel}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()


def _code_files() -> list[tuple[str, Path]]:
    import importlib.util

    files = []
    for pkg in PACKAGES:
        spec = importlib.util.find_spec(pkg)
        if spec is None or not spec.submodule_search_locations:
            continue
        root = Path(next(iter(spec.submodule_search_locations)))
        for f in root.rglob("*"):
            rel = f.relative_to(root)
            if f.suffix in CODE_SUFFIXES and f.is_file() and "__pycache__" not in rel.parts:
                files.append((f"{pkg}/{rel.as_posix()}", f))
    return sorted(files)


def code_digest() -> str:
    """SHA-256 over the toolkit's source files (relative path and contents of each, sorted by path);
    computed once per process."""
    global _CODE
    if _CODE is None:
        h = hashlib.sha256()
        for rel, f in _code_files():
            h.update(rel.encode() + b"\0" + f.read_bytes() + b"\0")
        _CODE = h.hexdigest()
    return _CODE


def toolkit_version() -> str:
    from imaginenav_data import __version__

    return __version__


def code_provenance() -> dict:
    """What made a result apart from its inputs: the toolkit version and the code digest."""
    return {"toolkit_version": toolkit_version(), "code_digest": code_digest()}


def _checkpoint_entry(path) -> dict:
    """The file :func:`imaginenav_train.checkpoints.load_checkpoint` reads for ``path`` (a run folder
    resolves to best, else last) and the SHA-256 of it and of its JSON config."""
    try:
        from imaginenav_train.checkpoints import resolve_checkpoint

        weights = resolve_checkpoint(path)
    except Exception:  # a missing checkpoint is the option checks' business; here it has no digest
        weights = Path(path)
    return {"file": str(weights), "sha256": file_sha256(weights),
            "config_sha256": file_sha256(weights.with_suffix(".json")) if weights.suffix == ".safetensors" else None}


def _encoder_entry(text: str) -> dict | None:
    """The weights file behind a ``--memory-encoder`` path (``w2i:RUN``, ``dinov2:PATH`` or a PATH)."""
    if text in ("w2i", "stats"):
        return None
    if text.startswith("w2i:"):
        return _checkpoint_entry(text[4:])
    path = Path(text[len("dinov2:"):] if text.startswith("dinov2:") else text)
    if not path.exists():
        return None
    try:
        from imaginenav_eval.agent.encoders import _find_weights, _is_w2i_checkpoint

        if _is_w2i_checkpoint(path):
            return _checkpoint_entry(path)
        weights = _find_weights(path)
    except Exception:
        weights = path
    return {"file": str(weights), "sha256": file_sha256(weights)}


def _plugin_entry(target: str) -> dict | None:
    """The source file of a ``module:callable`` NVS plugin (not imported here)."""
    import importlib.util

    mod = target.partition(":")[0]
    try:
        spec = importlib.util.find_spec(mod)
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.origin or not Path(spec.origin).is_file():
        return None
    return {"file": spec.origin, "sha256": file_sha256(spec.origin)}


def input_files(spec: dict) -> dict:
    """``{option: {"file", "sha256", ...}}`` for every file the agent options ``spec`` name."""
    out = {}
    for opt, key in (("--w2i", "w2i"), ("--pointnav", "pointnav"), ("--perception", "perception"),
                     ("--matcher", "matcher")):
        if spec.get(key):
            out[opt] = _checkpoint_entry(spec[key])
    enc = spec.get("memory_encoder")
    if enc and spec.get("memory", "none") != "none":
        got = _encoder_entry(str(enc))
        if got:
            out["--memory-encoder"] = got
    nvs = str(spec.get("nvs") or "")
    if ":" in nvs:
        got = _plugin_entry(nvs)
        if got:
            out["--nvs"] = got
    prompt = (spec.get("vlm") or {}).get("prompt_file")
    if prompt:
        out["--vlm-prompt"] = {"file": str(prompt), "sha256": file_sha256(prompt)}
    return out


def run_provenance(spec: dict) -> dict:
    """The provenance record of a run with agent options ``spec`` (an AgentOptions's JSON)."""
    return {**code_provenance(), "inputs": input_files(spec)}


def _short(v) -> str:
    return v[:12] if isinstance(v, str) else "none"


def provenance_changes(old: dict | None, new: dict) -> list[str]:
    """What differs between a recorded provenance and the current one, one phrase each (empty: the
    same). A missing record (a result from before these records) is a change."""
    if not isinstance(old, dict) or not old:
        return ["no code or checkpoint digests recorded: an older imaginenav made it"]
    changes = []
    if old.get("toolkit_version") != new.get("toolkit_version"):
        changes.append(f"imaginenav {old.get('toolkit_version')} -> {new.get('toolkit_version')}")
    if old.get("code_digest") != new.get("code_digest"):
        changes.append(f"code digest {_short(old.get('code_digest'))} -> {_short(new.get('code_digest'))}")
    a, b = old.get("inputs") or {}, new.get("inputs") or {}
    if "inputs" in new or "inputs" in old:
        for opt in sorted(set(a) | set(b)):
            ea, eb = a.get(opt) or {}, b.get(opt) or {}
            if ea.get("sha256") != eb.get("sha256"):
                changes.append(f"{opt} sha256 {_short(ea.get('sha256'))} -> {_short(eb.get('sha256'))}")
            elif ea.get("config_sha256") != eb.get("config_sha256"):
                changes.append(f"{opt} config sha256 {_short(ea.get('config_sha256'))} -> "
                               f"{_short(eb.get('config_sha256'))}")
    return changes


def stale_line(where, episodes: int, changes: list[str], fix: str) -> str:
    """The one-line refusal: ``RUN: its N finished episodes were made by other code/checkpoints (what
    changed); FIX``."""
    n = int(episodes)
    return (f"{where}: its {n} finished episode{'s were' if n != 1 else ' was'} made by other code/checkpoints "
            f"({'; '.join(changes)}); {fix}")


def stale_record(changes: list[str], episodes: int, **extra) -> dict:
    """What ``--accept-stale`` kept, for config.json / summary.json / card.json."""
    import datetime as _dt

    at = _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()
    return {"what": "; ".join(changes), "episodes": int(episodes), "at": at, **extra}


def stale_text(records) -> str:
    """One line for summaries and tables: the episodes kept with --accept-stale, and from what."""
    parts = []
    for r in records or []:
        src = f" from {r['from']}" if r.get("from") else ""
        n = r.get("episodes", "?")
        parts.append(f"{n} episode{'' if n == 1 else 's'}{src} made by other code/checkpoints ({r.get('what')}), "
                     f"kept with --accept-stale at {r.get('at')}")
    return "; ".join(parts)
