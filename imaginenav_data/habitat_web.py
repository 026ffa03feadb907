"""Habitat-Web ObjectNav demonstrations: ``reference_replay`` episodes + frames rendered elsewhere.

Input files: ``*.json.gz`` (or ``*.json``), each ``{"episodes": [...]}`` (a bare list also works),
a folder is searched recursively in name order. Per episode we use ``episode_id``, ``scene_id``,
``object_category`` and ``reference_replay``: a list of steps ``{"action": "MOVE_FORWARD" | int,
"agent_state": {"position": [x, y, z], "rotation": [x, y, z, w]}}`` (Habitat frame: y up, the agent
looks along -z; see :mod:`imaginenav_data.poses`).

How steps become frames (``reference_replay[i].action`` is the action that LED to
``reference_replay[i].agent_state``, which is how Habitat-Web's replay scripts step the simulator):

* ``reference_replay[0]`` is the synthetic STOP carrying the start state: it becomes frame 0 (its
  own action is ignored).
* Frame ``i`` is step ``i``: pose ``habitat_to_floor(position, rotation)``; its action (the one
  taken AFTER seeing it) is ``reference_replay[i + 1].action``.
* The first STOP after step 0 ends the episode; that step is dropped as a frame (STOP does not
  move, so it only repeats the previous pose) and the frame before it carries STOP. Steps after
  it, if any, are ignored (counted in ``info["ignored_steps_after_stop"]``). A replay without a
  final STOP keeps all steps; its last frame gets STOP and ``info["truncated"] = True``.
* LOOK_UP / LOOK_DOWN do not change the floor pose; the camera pitch they imply
  (+30 / -30 degrees each) is kept per frame in ``info["camera_pitch_deg"]`` when not all zero.
* Rotations must be unit quaternions about the vertical: an all-zero or non-unit quaternion,
  or one tilted more than ``poses.MAX_TILT_DEG`` (1 degree) off the vertical, is an error
  naming the file, episode and step (a floor-plane agent only turns about +y). An episode
  without a ``scene_id`` is an error too (the split is by scene).

Frames layout (rendered by you, e.g. by replaying the actions in Habitat-Sim), for each episode:

    FRAMES/<scene>/<episode_id>/rgb/<step:05d>.png      (or .jpg)   8-bit RGB
    FRAMES/<scene>/<episode_id>/depth/<step:05d>.npy                float32 metres (H, W)
                                     depth/<step:05d>.png           or 16-bit millimetres
or, when an episode id belongs to one episode of the whole input, ``FRAMES/<episode_id>/{rgb,depth}/...``
(the ``<scene>`` form is looked for first; frames are matched by (scene, episode): a flat folder
whose id repeats in another scene is an error naming both episodes, and so is a flat match when
``FRAMES`` is another scene's own folder). ``<scene>`` is the scene file's stem
(``mp3d/17DRP5sb8fy/17DRP5sb8fy.glb`` → ``17DRP5sb8fy``), ``<step>`` the reference_replay index.
Extra files (e.g. the frame of the final STOP step) are ignored.

Our episode ids are ``"<scene>:<episode_id>"`` (Habitat-Web's ids repeat across scenes),
``scene_id`` is ``<scene>``, ``goal`` is ``{"type": "objectnav", "category": object_category}``,
``success`` is the episode's ``info["success"]`` when present, otherwise whether the replay ended
with STOP (the released demonstrations are the successful ones).
"""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import numpy as np

from imaginenav_data import encoding
from imaginenav_data.errors import UserError
from imaginenav_data.poses import habitat_rotation_problem, habitat_to_floor
from imaginenav_data.schema import ACTION_NAMES, LOOK_DOWN, LOOK_UP, NUM_ACTIONS, STOP, Episode, TrajectoryError

PITCH_STEP_DEG = 30.0
_ACTION_CODES = {name: code for code, name in enumerate(ACTION_NAMES)}
_ACTION_CODES.update({"FORWARD": 1, "MOVEFORWARD": 1, "TURNLEFT": 2, "TURNRIGHT": 3, "LOOKUP": 4, "LOOKDOWN": 5})


def parse_action(a, where: str) -> int:
    """Habitat action name (any case, ``MOVE_FORWARD``/``moveForward``) or int code → our code."""
    if isinstance(a, bool):
        raise TrajectoryError(f"{where}: unknown action {a!r}")
    if isinstance(a, (int, np.integer)):
        if 0 <= int(a) < NUM_ACTIONS:
            return int(a)
        raise TrajectoryError(f"{where}: unknown action code {int(a)}")
    if isinstance(a, str):
        key = a.strip().upper()
        if key not in _ACTION_CODES:
            key = key.replace("_", "")
        if key in _ACTION_CODES:
            return _ACTION_CODES[key]
    raise TrajectoryError(f"{where}: unknown action {a!r}")


def scene_stem(scene_id: str) -> str:
    name = Path(str(scene_id)).name
    return name.split(".")[0] or str(scene_id)


def episode_files(path) -> list[Path]:
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise UserError(f"{path}: no such file or folder")
    return sorted(p for p in path.rglob("*") if p.is_file() and p.name.endswith((".json.gz", ".json")))


def looks_like_habitat_web(path) -> bool:
    path = Path(path)
    if path.is_file():
        return path.name.endswith((".json.gz", ".json"))
    return path.is_dir() and any(p.name.endswith(".json.gz") for p in path.rglob("*.json.gz"))


_CACHE: dict[str, list] = {}


def load_file(path) -> list[dict]:
    """The episode list of one file (cached: the last file read in this process)."""
    key = str(path)
    if key in _CACHE:
        return _CACHE[key]
    try:
        if key.endswith(".gz"):
            with gzip.open(key, "rt", encoding="utf-8") as f:
                data = json.load(f)
        else:
            with open(key, encoding="utf-8") as f:
                data = json.load(f)
    except (OSError, EOFError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise TrajectoryError(f"{path}: unreadable Habitat-Web episode file ({exc})") from None
    episodes = data.get("episodes") if isinstance(data, dict) else data
    if not isinstance(episodes, list):
        raise TrajectoryError(f"{path}: no 'episodes' list")
    _CACHE.clear()
    _CACHE[key] = episodes
    return episodes


def replay_to_trajectory(replay, where: str):
    """``reference_replay`` → (pose (K, 3), action (K,), pitch_deg (K,), info). See the module docstring."""
    if not isinstance(replay, list) or len(replay) == 0:
        raise TrajectoryError(f"{where}: empty episode (no reference_replay steps)")
    actions = [STOP]
    end = None
    for i in range(1, len(replay)):
        step = replay[i]
        if not isinstance(step, dict) or "action" not in step:
            raise TrajectoryError(f"{where}, frame {i}: reference_replay step {i} lacks an action")
        actions.append(parse_action(step["action"], f"{where}, frame {i}"))
        if actions[-1] == STOP:
            end = i
            break
    info: dict = {}
    if end is None:
        k = len(replay)
        info["truncated"] = True
    else:
        k = end
        if len(replay) - 1 - end > 0:
            info["ignored_steps_after_stop"] = len(replay) - 1 - end
    pos = np.empty((k, 3))
    rot = np.empty((k, 4))
    for i in range(k):
        step = replay[i]
        st = step.get("agent_state") if isinstance(step, dict) else None
        if isinstance(step, dict) and "agent_state" in step and st is None:
            raise TrajectoryError(
                f"{where}, frame {i}: reference_replay step {i} has agent_state null: this file carries actions "
                f"but no poses (PIRLNav / HM3D human demonstrations are released this way); replay its actions "
                f"in Habitat-Sim to record poses and frames first (docs/data.md, 'Habitat-Web and PIRLNav')"
            )
        if not isinstance(st, dict) or st.get("position") is None or st.get("rotation") is None:
            raise TrajectoryError(f"{where}, frame {i}: reference_replay step {i} lacks agent_state position/rotation")
        p, q = st["position"], st["rotation"]
        if isinstance(q, dict):
            q = [q.get("x"), q.get("y"), q.get("z"), q.get("w")]
        try:
            pos[i] = np.asarray(p, dtype=np.float64).reshape(3)
            rot[i] = np.asarray(q, dtype=np.float64).reshape(4)
        except (TypeError, ValueError):
            raise TrajectoryError(
                f"{where}, frame {i}: agent_state position must be [x, y, z] and rotation [x, y, z, w]"
            ) from None
    bad = ~(np.isfinite(pos).all(axis=1) & np.isfinite(rot).all(axis=1))
    if bad.any():
        raise TrajectoryError(f"{where}, frame {int(np.argmax(bad))}: pose is NaN or infinite")
    problem = habitat_rotation_problem(rot)
    if problem is not None:
        i, why = problem
        raise TrajectoryError(f"{where}, frame {i}: reference_replay step {i}: agent_state {why}")
    pose = habitat_to_floor(pos, rot)
    act = np.array([actions[i + 1] if i + 1 < len(actions) else STOP for i in range(k)], np.int64)
    if end is not None:
        act[k - 1] = STOP
    look = np.array([0.0] + [PITCH_STEP_DEG if a == LOOK_UP else -PITCH_STEP_DEG if a == LOOK_DOWN else 0.0
                             for a in actions[1:k]])
    pitch = np.cumsum(look)
    return pose, act, pitch, info


def list_episodes(path) -> list[dict]:
    """Cheap listing (no frames read): one dict per episode with file, index, ids and num_frames."""
    out = []
    seen: set[str] = set()
    files = episode_files(path)
    by_raw: dict[str, list[str]] = {}
    if not files:
        raise UserError(f"{path}: no Habitat-Web *.json.gz episode files found")
    for file in files:
        for idx, ep in enumerate(load_file(file)):
            raw = str(ep.get("episode_id", idx)) if isinstance(ep, dict) else str(idx)
            if not isinstance(ep, dict):
                raise TrajectoryError(f"{file}: episode #{idx} is not an object")
            sid = ep.get("scene_id")
            if not isinstance(sid, str) or not sid.strip():
                raise TrajectoryError(
                    f"{file}: episode #{idx} (episode_id {raw!r}): no scene_id "
                    f"(splits are made by scene, so every episode needs one)"
                )
            scene = scene_stem(sid)
            eid = f"{scene}:{raw}"
            if eid in seen:
                raise TrajectoryError(f"{file}: episode {eid!r} appears twice")
            seen.add(eid)
            replay = ep.get("reference_replay")
            where = f"{file}: episode {eid!r}"
            entry = dict(
                file=str(file),
                index=idx,
                episode_id=eid,
                raw_episode_id=raw,
                scene_id=scene,
                num_frames=0,
                error=None,
            )
            try:
                pose, _, _, _ = replay_to_trajectory(replay, where)
                entry["num_frames"] = len(pose)
            except TrajectoryError as exc:
                entry["error"] = str(exc)  # reported when the episode is read
            by_raw.setdefault(raw, []).append(eid)
            out.append(entry)
    for entry in out:  # episodes whose raw id repeats in another scene: no flat FRAMES/<episode_id>/ match
        entry["same_raw_id"] = [e for e in by_raw[entry["raw_episode_id"]] if e != entry["episode_id"]]
    entry_scenes = sorted({e["scene_id"] for e in out})
    for entry in out:
        entry["scenes"] = entry_scenes
    return out


def find_frames_dir(frames_root, scene: str, raw_id: str, *, same_raw_id=(), scenes=()) -> Path | None:
    """The frames folder of episode ``raw_id`` of ``scene``: ``FRAMES/<scene>/<raw_id>/``, else the
    flat ``FRAMES/<raw_id>/`` — but only when that id belongs to no other listed episode
    (``same_raw_id``: their ``<scene>:<id>``; an ambiguous flat match is a :class:`TrajectoryError`
    naming both) and ``FRAMES`` is not another listed scene's own folder (``scenes``)."""
    root = Path(frames_root)
    nested = root / scene / raw_id
    if nested.is_dir():
        return nested
    flat = root / raw_id
    if not flat.is_dir():
        return None
    eid = f"{scene}:{raw_id}"
    if root.name == scene:
        return flat  # FRAMES is this scene's own folder
    if root.name in scenes:
        raise TrajectoryError(
            f"{flat}: episode {eid!r}: --habitat-frames {root} is the frames folder of scene {root.name!r}, "
            f"so {raw_id}/ there is not episode {eid!r}'s; point --habitat-frames at the folder that holds "
            f"<scene>/<episode_id>/"
        )
    if same_raw_id:
        raise TrajectoryError(
            f"{flat}: ambiguous frames folder: episode id {raw_id!r} belongs to {eid!r} and "
            f"{', '.join(repr(e) for e in same_raw_id)} (Habitat-Web ids repeat across scenes); "
            f"put each episode's frames in FRAMES/<scene>/<episode_id>/"
        )
    return flat


def _frame_files(folder: Path, exts: tuple[str, ...]) -> dict[int, Path]:
    files: dict[int, Path] = {}
    if not folder.is_dir():
        return files
    for p in folder.iterdir():
        if p.suffix.lower() in exts and p.stem.isdigit():
            step = int(p.stem)
            if step not in files or exts.index(p.suffix.lower()) < exts.index(files[step].suffix.lower()):
                files[step] = p
    return files


def read_episode(entry: dict, frames_root, *, depth_png_unit: str = "mm") -> Episode:
    """Build the :class:`Episode` of a listing entry, joining the rendered frames."""
    file = entry["file"]
    ep = load_file(file)[int(entry["index"])]
    eid = entry["episode_id"]
    where = f"{file}: episode {eid!r}"
    if entry.get("error"):
        raise TrajectoryError(entry["error"])
    pose, action, pitch, info = replay_to_trajectory(ep.get("reference_replay"), where)
    k = len(pose)
    if frames_root is None:
        raise UserError(f"{file}: Habitat-Web input needs the rendered frames: pass --habitat-frames DIR "
                        f"(FRAMES/<scene>/<episode_id>/{{rgb,depth}}/<step:05d>.*; see docs/data.md)")
    fdir = find_frames_dir(frames_root, entry["scene_id"], entry["raw_episode_id"],
                           same_raw_id=entry.get("same_raw_id", ()), scenes=entry.get("scenes", ()))
    if fdir is None:
        raise TrajectoryError(
            f"{Path(frames_root) / entry['scene_id'] / entry['raw_episode_id']}: episode {eid!r}: "
            f"no frames folder (looked for FRAMES/<scene>/<episode_id>/ and FRAMES/<episode_id>/)"
        )
    rgb_files = _frame_files(fdir / "rgb", (".png", ".jpg", ".jpeg"))
    depth_files = _frame_files(fdir / "depth", (".npy", ".png"))
    for name, files in (("rgb", rgb_files), ("depth", depth_files)):
        missing = [s for s in range(k) if s not in files]
        if missing:
            raise TrajectoryError(
                f"{fdir / name}: episode {eid!r}, frame {missing[0]}: mismatched lengths: the replay has "
                f"{k} frames (steps 0..{k - 1}) but {len(missing)} {name} file(s) are missing, "
                f"first {missing[0]:05d}"
            )
    rgb = None
    depth = None
    for t in range(k):
        try:
            img = encoding.read_rgb_file(rgb_files[t])
        except (encoding.DecodeError, OSError) as exc:
            raise TrajectoryError(f"{rgb_files[t]}: episode {eid!r}, frame {t}: {exc}") from None
        try:
            dep = encoding.read_depth_file(depth_files[t], png_unit=depth_png_unit)
        except (encoding.DecodeError, OSError) as exc:
            raise TrajectoryError(f"{depth_files[t]}: episode {eid!r}, frame {t}: {exc}") from None
        if rgb is None:
            rgb = np.empty((k, *img.shape), np.uint8)
            depth = np.empty((k, *dep.shape), np.float32)
        if img.shape != rgb.shape[1:]:
            raise TrajectoryError(f"{rgb_files[t]}: episode {eid!r}, frame {t}: image size changes within the episode")
        if dep.shape != img.shape[:2]:
            raise TrajectoryError(
                f"{depth_files[t]}: episode {eid!r}, frame {t}: depth is {dep.shape[1]}x{dep.shape[0]}, "
                f"RGB is {img.shape[1]}x{img.shape[0]}"
            )
        rgb[t] = img
        depth[t] = dep
    if np.any(pitch != 0):
        info["camera_pitch_deg"] = [float(p) for p in pitch]
    ep_info = ep.get("info") if isinstance(ep.get("info"), dict) else {}
    success = bool(ep_info["success"]) if "success" in ep_info else not info.get("truncated", False)
    info.update(habitat_episode_id=entry["raw_episode_id"], habitat_scene_id=str(ep.get("scene_id", "")),
                source_file=str(file))
    episode = Episode(
        episode_id=eid,
        scene_id=entry["scene_id"],
        rgb=rgb,
        depth=depth,
        pose=pose,
        action=action,
        goal={"type": "objectnav", "category": str(ep.get("object_category", "object"))},
        success=success,
        info=info,
    )
    return episode.validate(source=str(file))
