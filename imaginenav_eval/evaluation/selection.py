"""Which episodes a run evaluates: the source (file, split or seeds), ``--limit``, ``--shard``, and the
per-episode seed."""

from __future__ import annotations

import copy
import hashlib
from pathlib import Path

from imaginenav_data.errors import UserError

EVAL_TASKS = ("objectnav", "insinav")

# Episodes generated for a split (or seed range) in this process, checksum checked: the quickstart and the
# ablations run many eval rows in one process, and each would otherwise regenerate (and re-checksum) the whole
# split, a few seconds per row. Generation is deterministic in the key; callers get copies.
_GENERATED: dict[tuple, list] = {}


def select_episodes(episodes_file=None, split=None, seeds=None, task: str = "all", per_scene: int | None = None,
                    progress: bool = False):
    """The full episode list of a source, filtered by task; returns (episodes, source dict).

    ``task``: objectnav | insinav | all (= objectnav + insinav; PointNav episodes belong to
    ``imaginenav eval pointnav``). The list order is the file's (or the split's) order; an episode's
    index in it is its canonical place in every summary.
    """
    from imaginenav_eval.sim import generator_version
    from imaginenav_eval.sim.episodes import generate_split_episodes, load_episodes

    if task not in (*EVAL_TASKS, "all"):
        raise UserError(f"--task {task!r}: choose objectnav, insinav or all")
    given = [n for n, v in (("--episodes", episodes_file), ("--split", split), ("--seeds", seeds)) if v is not None]
    if len(given) != 1:
        raise UserError("give exactly one episode source: --episodes FILE, --split NAME or --seeds A..B"
                        + (f" (got {' and '.join(given)})" if given else ""))
    tasks = EVAL_TASKS if task == "all" else (task,)
    if episodes_file is not None:
        path = Path(episodes_file)
        eps = load_episodes(path)
        sha = hashlib.sha256(path.read_bytes()).hexdigest()
        source = {"episodes_file": str(path), "sha256": sha}
        kept = [e for e in eps if e.task in tasks]
        if not kept:
            have = sorted({e.task for e in eps})
            raise UserError(f"{path}: no {'/'.join(tasks)} episodes (the file holds {', '.join(have) or 'none'})")
    else:
        from imaginenav_eval.evaluation.splits import episodes_checksum, load_split, parse_seed_range

        if split is not None:
            sp = load_split(split)
            sp.check_version()
            preset = sp.preset
            house_seeds, per = sp.seeds, dict(sp.episodes_per_scene)
            ep_seed = sp.episode_seed
            source = {"split": sp.name}
        else:
            house_seeds = parse_seed_range(seeds)
            preset = "standard"
            per = {"objectnav": 10, "insinav": 5}
            ep_seed = 0
            source = {"seeds": seeds}
        if per_scene is not None:
            if per_scene < 1:
                raise UserError(f"--per-scene {per_scene}: must be positive")
            per = {t: per_scene for t in per}
            source["per_scene"] = per_scene
        gen_tasks = {t: per.get(t, 10 if split is None else 0) for t in tasks}
        gen_tasks = {t: n for t, n in gen_tasks.items() if n > 0}
        if not gen_tasks:
            raise UserError(f"--split {split}: has no {'/'.join(tasks)} episodes")
        full_split = split is not None and per_scene is None
        if full_split:  # generate every task of the split, so its checksum can be checked
            gen_tasks_all = dict(per)
        else:
            gen_tasks_all = gen_tasks
        memo_key = (tuple(house_seeds), tuple(sorted(gen_tasks_all.items())), ep_seed, preset,
                    sp.checksums.get("episodes") if full_split else None)
        eps = _GENERATED.get(memo_key)
        checked = full_split and bool(sp.checksums.get("episodes"))
        cached = _cache_entry(sp.name, memo_key, preset) if eps is None and checked else None
        if cached is not None:
            eps = _load_cached(*cached)
        if eps is None:
            eps, houses, _ = generate_split_episodes(house_seeds, gen_tasks_all, ep_seed, progress=progress,
                                                     preset=preset)
            if checked:
                checksum = episodes_checksum([e.to_json(houses[e.seed]) for e in eps])
                if checksum != sp.checksums["episodes"]:
                    raise UserError(f"{sp.path}: the generator now gives different episodes than the split "
                                    f"recorded (sha256 {checksum[:12]} != {sp.checksums['episodes'][:12]})")
                if cached is not None:
                    _save_cached(*cached, eps)
            del houses
        _GENERATED[memo_key] = eps
        kept = [copy.deepcopy(e) for e in eps if e.task in gen_tasks]
        source["episode_seed"] = ep_seed
        source["generator_version"] = generator_version(preset)
    source["task"] = task
    keys = [(e.scene_id, e.episode_id) for e in kept]
    if len(set(keys)) != len(keys):
        dup = next(k for k in keys if keys.count(k) > 1)
        raise UserError(f"{source.get('episodes_file', 'episodes')}: episode {dup[1]} of {dup[0]} appears twice")
    return kept, source


# ------------------------------------------------------------------ the split cache on disk
#
# A split's episodes, generated and checked against the checksum the split records, are kept on disk so
# that the next process (every `imaginenav eval`, `bench eval` row and ablation) loads them instead of
# generating the split again (houses, navigation grids and every goal's distance field: 3-5 s for
# grid-val on a 2-core machine). An entry is keyed by everything generation depends on: the source
# (house seeds, episodes per scene, episode seed, preset, recorded checksum), the generator version,
# the toolkit's code digest and the versions of the numerical libraries; anything else, or a file that
# does not load, and the split is generated (and checked) again. IMAGINENAV_CACHE=DIR moves the cache
# (default: $XDG_CACHE_HOME/imaginenav, else ~/.cache/imaginenav); IMAGINENAV_CACHE=off turns it off.

CACHE_FORMAT = "imaginenav-split-episodes/1"


def cache_dir() -> Path | None:
    """Where the split cache lives, or None when ``IMAGINENAV_CACHE`` turns it off."""
    import os

    v = os.environ.get("IMAGINENAV_CACHE")
    if v is not None:
        return None if v.strip().lower() in ("", "0", "off", "no", "none") else Path(v).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "imaginenav"


def _cache_key(memo_key: tuple, preset: str) -> str:
    import json
    import sys
    from importlib import metadata

    from imaginenav_eval.evaluation.provenance import code_digest
    from imaginenav_eval.sim import generator_version

    libs = {}
    for dist in ("numpy", "scipy", "scikit-fmm", "opencv-python-headless"):
        try:
            libs[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            libs[dist] = None
    blob = json.dumps([CACHE_FORMAT, repr(memo_key), generator_version(preset), code_digest(), libs,
                       sys.version_info[:2]], sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def _cache_entry(name: str, memo_key: tuple, preset: str) -> tuple[Path, str] | None:
    """(the entry's file, its full key) for a split, or None when the cache is off."""
    root = cache_dir()
    if root is None:
        return None
    key = _cache_key(memo_key, preset)
    return root / "episodes" / f"{name}-{key[:20]}.pkl", key


def _load_cached(path: Path, key: str):
    """The split's episodes from the cache, or None (no entry, other code or libraries, an unreadable file)."""
    import pickle

    from imaginenav_eval.sim.episodes import NavEpisode

    if not path.is_file():
        return None
    try:
        with open(path, "rb") as f:
            d = pickle.load(f)
        if d.get("format") != CACHE_FORMAT or d.get("key") != key:
            return None
        eps = d["episodes"]
        if not isinstance(eps, list) or not eps or not all(isinstance(e, NavEpisode) for e in eps):
            return None
        return eps
    except Exception:  # a truncated or foreign file: generate the split instead
        return None


def _save_cached(path: Path, key: str, eps) -> None:
    """Write the checked episodes (temporary file, then rename); older entries of the split go. A cache
    that cannot be written (read-only home, full disk) costs only the next process's generation."""
    import os
    import pickle
    import tempfile

    name = path.name.rsplit("-", 1)[0]
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
        with os.fdopen(fd, "wb") as f:
            pickle.dump({"format": CACHE_FORMAT, "key": key, "episodes": eps}, f, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(tmp, path)
        for old in path.parent.glob(f"{name}-*.pkl"):
            if old != path:
                old.unlink(missing_ok=True)
    except OSError:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)


def limit_indices(n_total: int, limit: int | None) -> list[int]:
    """``--limit N``: N indices spread evenly over the list (so a subset covers houses and tasks)."""
    if limit is None or limit >= n_total:
        return list(range(n_total))
    if limit < 1:
        raise UserError(f"--limit {limit}: must be positive")
    return sorted({int(i * n_total // limit) for i in range(limit)})


def shard_indices(indices: list[int], shard) -> list[int]:
    """``--shard i/n``: every n-th episode of the (limited) list starting at i — deterministic, balanced."""
    if shard is None:
        return list(indices)
    i, n = shard
    return [idx for k, idx in enumerate(indices) if k % n == i]


def episode_key(scene_id: str, episode_id: str) -> str:
    return f"{scene_id}::{episode_id}"


def episode_seed(seed: int, scene_id: str, episode_id: str) -> int:
    h = hashlib.sha256(f"{seed}|{scene_id}|{episode_id}".encode()).digest()
    return int.from_bytes(h[:4], "little")
