"""The trajectory schema: what one demonstration episode holds, and the action codes.

Every trajectory source (our simulator's demonstrators, Habitat-Web replays, foreign LeRobot
recordings) is turned into :class:`Episode` objects; every writer takes them and every reader
gives them back, so the (O_t, P_t+T) pair builder only ever sees this one shape.

Per frame ``t`` (``T`` frames):
    rgb     uint8   (T, H, W, 3)
    depth   float32 (T, H, W)      metres (z-depth; see the simulator's depth convention)
    pose    float64 (T, 3)         (x, y, yaw) in the floor frame of :mod:`imaginenav_data.poses`
    action  int64   (T,)           the action taken AFTER observing frame t (codes below);
                                   the last frame of an episode normally carries STOP
Per episode:
    episode_id  str    unique within a dataset
    scene_id    str    the house / scan the episode was recorded in (splits are made by scene)
    goal        dict   JSON-able, e.g. {"type": "objectnav", "category": "chair"} or
                       {"type": "pointnav", "position": [x, y]} or
                       {"type": "insinav", "instance_id": 7, "category": "bed"}
    success     bool   whether the demonstration ended in success
    info        dict   JSON-able extras (demonstrator name, seed, geodesic distance, ...)
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

import numpy as np

# Habitat's discrete action order.
STOP = 0
MOVE_FORWARD = 1
TURN_LEFT = 2
TURN_RIGHT = 3
LOOK_UP = 4
LOOK_DOWN = 5
ACTION_NAMES = ("STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT", "LOOK_UP", "LOOK_DOWN")
NUM_ACTIONS = len(ACTION_NAMES)


class TrajectoryError(ValueError):
    """Bad trajectory data. The message names the file, episode and frame where known."""


@dataclasses.dataclass
class Episode:
    episode_id: str
    scene_id: str
    rgb: np.ndarray
    depth: np.ndarray
    pose: np.ndarray
    action: np.ndarray
    goal: dict = dataclasses.field(default_factory=dict)
    success: bool = False
    info: dict = dataclasses.field(default_factory=dict)
    # optional cache of encoded frames ({"png_level", "rgb": [png bytes], "depth": [bytes]}), filled
    # by encoding.pre_encode in a worker process so the writer does not encode again; not data
    encoded: dict | None = dataclasses.field(default=None, repr=False, compare=False)

    @property
    def num_frames(self) -> int:
        return int(len(self.pose))

    def validate(self, source: str = "<memory>") -> "Episode":
        """Raise :class:`TrajectoryError` naming ``source``, the episode and the frame on bad data."""
        where = f"{source}: episode {self.episode_id!r}"
        n = len(self.pose) if self.pose is not None else 0
        if n == 0:
            raise TrajectoryError(f"{where}: empty episode (0 frames)")
        for name, arr, tail in (
            ("rgb", self.rgb, None),
            ("depth", self.depth, None),
            ("pose", self.pose, (3,)),
            ("action", self.action, ()),
        ):
            if arr is None:
                raise TrajectoryError(f"{where}: missing {name}")
            if len(arr) != n:
                raise TrajectoryError(
                    f"{where}: mismatched lengths: {len(arr)} {name} frames but {n} poses"
                )
            if tail is not None and tuple(arr.shape[1:]) != tail:
                raise TrajectoryError(f"{where}: {name} has shape {arr.shape}, expected (T, {tail})")
        if self.rgb.ndim != 4 or self.rgb.shape[-1] != 3 or self.rgb.dtype != np.uint8:
            raise TrajectoryError(
                f"{where}: rgb must be uint8 (T, H, W, 3), got {self.rgb.dtype} {self.rgb.shape}"
            )
        if self.depth.ndim != 3 or self.depth.shape[1:] != self.rgb.shape[1:3]:
            raise TrajectoryError(
                f"{where}: depth must be (T, H, W) matching rgb {self.rgb.shape[1:3]}, "
                f"got {self.depth.shape}"
            )
        bad = ~np.isfinite(self.pose).all(axis=1)
        if bad.any():
            raise TrajectoryError(f"{where}, frame {int(np.argmax(bad))}: pose is NaN or infinite")
        act = np.asarray(self.action)
        if act.size and ((act < 0) | (act >= NUM_ACTIONS)).any():
            t = int(np.argmax((act < 0) | (act >= NUM_ACTIONS)))
            raise TrajectoryError(f"{where}, frame {t}: unknown action code {int(act[t])}")
        if not np.isfinite(self.depth).all():
            t = int(np.argmax(~np.isfinite(self.depth).reshape(n, -1).all(axis=1)))
            raise TrajectoryError(f"{where}, frame {t}: depth has NaN or infinite values")
        try:
            json.dumps(self.goal)
            json.dumps(self.info)
        except TypeError as exc:
            raise TrajectoryError(f"{where}: goal/info are not JSON-serialisable: {exc}") from None
        return self

    @classmethod
    def from_arrays(cls, episode_id, scene_id, rgb, depth, pose, action, **kw) -> "Episode":
        return cls(
            episode_id=str(episode_id),
            scene_id=str(scene_id),
            rgb=np.ascontiguousarray(rgb, dtype=np.uint8),
            depth=np.ascontiguousarray(depth, dtype=np.float32),
            pose=np.ascontiguousarray(pose, dtype=np.float64),
            action=np.ascontiguousarray(action, dtype=np.int64),
            **kw,
        )


def goal_text(goal: dict[str, Any]) -> str:
    """A short natural-language task string for a goal (used as LeRobot's ``task``)."""
    kind = goal.get("type", "objectnav")
    if kind == "objectnav":
        return f"find a {goal.get('category', 'object').replace('_', ' ')}"
    if kind == "insinav":
        return f"find the {goal.get('category', 'object').replace('_', ' ')} shown in the goal image"
    if kind == "pointnav":
        pos = goal.get("position", [math.nan, math.nan])
        return f"go to point ({pos[0]:.2f}, {pos[1]:.2f})"
    text = goal.get("text")
    if isinstance(text, str) and text.strip():
        return text  # a foreign dataset's own task text ({"type": "task", "text": ...}) is kept as it is
    return kind
