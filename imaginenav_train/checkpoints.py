"""Checkpoints: safetensors weights + a JSON config, loaded by one function that never unpickles.

A checkpoint ``<run>/<name>`` is two files written atomically:

* ``<name>.safetensors`` - the model's ``state_dict`` (safetensors: tensors only, no code);
  its header metadata (one key, ``imaginenav``) carries the format and the model kind;
* ``<name>.json`` - ``{"format", "kind", "weights": {"file", "sha256", "bytes"}, "config"}``,
  where ``config`` is the training's config dict (model kind, input size, normalisation, target
  statistics, the data card's digest, command line, seed, toolkit version, ...).

:func:`load_checkpoint` checks the format, the kind (against the caller's), the weights' size and
SHA-256 (a truncated or swapped file is named, never half-loaded) and the state dict against the
model its builder makes. Builders are looked up lazily from :data:`BUILDERS`, so loading a
Where2Imagine checkpoint never imports the PointNav code and vice versa.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import json
import os
import uuid
from pathlib import Path

from imaginenav_data.errors import UserError, first_line

CKPT_FORMAT = "imaginenav-checkpoint/1"
BUILDERS = {
    "where2imagine": "imaginenav_train.models:build_where2imagine",
    "pointnav": "imaginenav_train.pointnav:build_policy",
    "perception": "imaginenav_train.perception:build_segmenter",
    "matcher": "imaginenav_train.matcher:build_matcher",
}
PREFERRED = ("best", "last")  # what a run folder resolves to, in this order


def _builder(kind: str):
    mod, fn = BUILDERS[kind].split(":")
    return getattr(importlib.import_module(mod), fn)


def unwrap(model):
    """The plain module inside DistributedDataParallel / torch.compile wrappers."""
    while True:
        if hasattr(model, "module"):
            model = model.module
        elif hasattr(model, "_orig_mod"):
            model = model._orig_mod
        else:
            return model


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save_checkpoint(run_dir, name: str, model, config: dict) -> Path:
    """Write ``<run_dir>/<name>.safetensors`` and ``<name>.json``; returns the ``.safetensors`` path.

    Both files are written to temporary names and renamed (weights first, then the JSON that
    names their SHA-256), so a crash leaves either the old pair or a pair the loader rejects
    by name, never a silently inconsistent one. ``config["kind"]`` must be one of :data:`BUILDERS`.
    """
    from safetensors.torch import save_file

    from imaginenav_data.cards import write_json

    kind = config.get("kind")
    if kind not in BUILDERS:
        raise ValueError(f"config['kind'] must be one of {sorted(BUILDERS)}, got {kind!r}")
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    weights = run_dir / f"{name}.safetensors"
    state = {k: v.detach().to("cpu").contiguous().clone() for k, v in unwrap(model).state_dict().items()}
    tmp = weights.with_name(f".{weights.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        # one metadata key: safetensors orders several keys differently from run to run, and the bytes
        # of a checkpoint must depend only on its contents
        save_file(state, str(tmp), metadata={"imaginenav": json.dumps({"format": CKPT_FORMAT, "kind": kind},
                                                                      sort_keys=True)})
        digest, size = _sha256(tmp), tmp.stat().st_size
        os.replace(tmp, weights)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
    meta = {"format": CKPT_FORMAT, "kind": kind,
            "weights": {"file": weights.name, "sha256": digest, "bytes": size}, "config": config}
    write_json(run_dir / f"{name}.json", meta)
    return weights


def resolve_checkpoint(path) -> Path:
    """The ``.safetensors`` file for a run folder (best, else last), a ``.safetensors`` or a ``.json`` path."""
    p = Path(path)
    if p.is_dir():
        for name in PREFERRED:
            if (p / f"{name}.safetensors").is_file() or (p / f"{name}.json").is_file():
                return p / f"{name}.safetensors"
        raise UserError(f"{p}: no checkpoint in this folder (expected best.safetensors or last.safetensors)")
    if p.suffix == ".json":
        p = p.with_suffix(".safetensors")
    if p.suffix != ".safetensors":
        raise UserError(f"{p}: not a checkpoint (give a run folder or a .safetensors file)")
    if not p.exists() and not p.with_suffix(".json").exists():
        raise UserError(f"{p}: no such checkpoint")
    return p


def read_checkpoint_meta(path, kind: str | None = None) -> tuple[Path, dict]:
    """(weights path, checked JSON meta) without touching the weights' contents."""
    weights = resolve_checkpoint(path)
    meta_path = weights.with_suffix(".json")
    try:
        meta = json.loads(meta_path.read_text())
    except FileNotFoundError:
        raise UserError(f"{meta_path}: missing (a checkpoint is a .safetensors file and its .json config)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UserError(f"{meta_path}: unreadable checkpoint config ({first_line(exc)})") from None
    if not isinstance(meta, dict) or meta.get("format") != CKPT_FORMAT:
        raise UserError(f"{meta_path}: not an imaginenav checkpoint config (format is not {CKPT_FORMAT!r})")
    got = meta.get("kind")
    if got not in BUILDERS:
        raise UserError(f"{meta_path}: unknown model kind {got!r} (known: {', '.join(sorted(BUILDERS))})")
    if kind is not None and got != kind:
        raise UserError(f"{weights}: is a {got} checkpoint, not a {kind} one")
    cfg, w = meta.get("config"), meta.get("weights")
    if not isinstance(cfg, dict) or cfg.get("kind") != got:
        raise UserError(f"{meta_path}: bad checkpoint config (no 'config' dict of kind {got!r})")
    if not isinstance(w, dict) or not isinstance(w.get("sha256"), str) or not isinstance(w.get("bytes"), int):
        raise UserError(f"{meta_path}: bad checkpoint config (no weights digest)")
    return weights, meta


def load_checkpoint(path, kind: str | None = None, device="cpu"):
    """(model in eval mode on ``device``, config dict) from a run folder or checkpoint file.

    ``path``: a run folder (``best.*`` if present, else ``last.*``), a ``.safetensors`` file or
    its ``.json``. ``kind``: the expected model kind (None: any). Every problem - missing file,
    truncated or altered weights, a checkpoint of the other kind, a config the model cannot be
    built from, weights that do not fit the model - is a one-line :class:`UserError` naming the file.
    """
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    weights, meta = read_checkpoint_meta(path, kind)
    if not weights.is_file():
        raise UserError(f"{weights}: missing (its config {weights.with_suffix('.json').name} is there)")
    size = weights.stat().st_size
    if size != meta["weights"]["bytes"]:
        raise UserError(f"{weights}: truncated or altered ({size} bytes, its config says {meta['weights']['bytes']})")
    if _sha256(weights) != meta["weights"]["sha256"]:
        raise UserError(f"{weights}: altered or replaced (SHA-256 differs from its config)")
    try:
        state = load_file(str(weights), device="cpu")
    except (SafetensorError, OSError, ValueError) as exc:
        raise UserError(f"{weights}: unreadable safetensors file ({first_line(exc)})") from None
    config = meta["config"]
    try:
        model = _builder(meta["kind"])(config)
    except UserError as exc:
        raise UserError(f"{weights.with_suffix('.json')}: bad checkpoint config ({first_line(exc)})") from None
    except (KeyError, TypeError, ValueError) as exc:
        raise UserError(f"{weights.with_suffix('.json')}: bad checkpoint config "
                        f"({type(exc).__name__}: {first_line(exc)})") from None
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise UserError(f"{weights}: weights do not fit the {meta['kind']} model of its config "
                        f"({first_line(exc)})") from None
    model.to(device)
    model.eval()
    return model, config
