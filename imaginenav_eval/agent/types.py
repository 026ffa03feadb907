"""The agent's shared vocabulary: frames, observations, options, keyframes, decisions.

Every component of the ImagineNav++ agent (imagination, nvs, memory, planner, detector, controller)
speaks in these types, so each can be swapped without touching the others.

Frames
------
* **View frame i**: the agent's frame turned left by ``60° * i`` (panorama view ``i``; view 0 looks
  straight ahead). Where2Imagine predicts ``(dx right, dy forward, dtheta left)`` in a view frame
  (:mod:`imaginenav_data.poses` conventions).
* **Odometry frame**: what GPS+compass give, relative to the episode start. A pose there is
  ``(x, y, yaw)`` with the start at ``(0, 0)`` looking along ``+y`` (``yaw = pi/2``); ``x`` points
  to the start's right. So ``odom_pose(obs) = (gps[0], gps[1], pi/2 + compass)`` and the usual
  :func:`imaginenav_data.poses.compose_pose` / :func:`relative_pose` apply unchanged. The agent
  never sees floor-frame (simulator) coordinates.

Sensors and privilege
---------------------
The agent gets observations (the env's ``obs`` dict) and a :class:`Sensors` handle whose
``panorama()`` returns the 6-view panorama at the current pose (a 6-camera rig: no steps spent).
Whatever a real robot would not have goes through :class:`Privileged` only, and each component
that uses it lists a name in its ``privileged`` attribute (collected into every result).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, Protocol

import numpy as np

N_VIEWS = 6
VIEW_STEP = math.radians(60.0)

# names of privileged information, as they appear in every result's ``privileged`` list
PRIV_SEMANTIC_DETECTOR = "semantic-detector (ground-truth semantic sensor)"
PRIV_INSTANCE_DETECTOR = "instance-detector (ground-truth instance ids)"
PRIV_ORACLE_NVS = "oracle-nvs (renders the true view at imagined poses)"
PRIV_OFFLINE_PLANNER = "offline-planner semantics (ground-truth semantic maps of imagined views)"
PRIV_ORACLE_CONTROLLER = "oracle-controller (simulator shortest paths)"
PRIV_ORACLE_AGENT = "oracle-agent (simulator shortest path to the goal)"
PRIV_GOAL_CATEGORY = "goal-category-text (the InsINav goal instance's category as text)"

# What each privilege opens to the agent. The runner gives the agent exactly the union of what its
# components declare and strips the rest (:func:`imaginenav_eval.agent.sim_bridge.episode_inputs`):
#   semantic / instance   the ground-truth label maps in observations and panoramas (and in the
#                         views the simulator handle renders)
#   simulator             the simulator handle (true views at any pose, shortest paths)
#   goal-instance-id      ``Goal.instance_id`` (InsINav)
#   goal-category         ``Goal.category`` and the ``objectgoal`` observation on InsINav episodes
# The true floor-frame pose is opened by no privilege: no component needs it.
PRIV_ACCESS: dict[str, frozenset[str]] = {
    PRIV_SEMANTIC_DETECTOR: frozenset({"semantic"}),
    PRIV_INSTANCE_DETECTOR: frozenset({"instance", "goal-instance-id"}),
    # the offline planner scores the imagined views' semantic maps: rendered (oracle NVS) or warped
    # from the panorama's (warp NVS)
    PRIV_OFFLINE_PLANNER: frozenset({"semantic"}),
    PRIV_ORACLE_NVS: frozenset({"simulator"}),
    PRIV_ORACLE_CONTROLLER: frozenset({"simulator"}),
    PRIV_ORACLE_AGENT: frozenset({"simulator"}),
    PRIV_GOAL_CATEGORY: frozenset({"goal-category"}),
}


def access_of(privileged) -> frozenset[str]:
    """What a list of privilege names opens (see :data:`PRIV_ACCESS`); a name the table does not know
    (a plugin's own) opens nothing."""
    out: set[str] = set()
    for p in privileged or ():
        out |= PRIV_ACCESS.get(p, frozenset())
    return frozenset(out)


def privileged_for(component, task: str) -> list[str]:
    """A component's privileges on ``task``: its ``privileged_for(task)`` where it has one (some
    depend on the task), else its ``privileged`` list."""
    if component is None:
        return []
    fn = getattr(component, "privileged_for", None)
    return list(fn(task) if callable(fn) else (getattr(component, "privileged", None) or []))


def uses_simulator(component, task: str | None = None) -> bool:
    """Whether ``component`` declares a privilege that opens the simulator handle."""
    names = privileged_for(component, task) if task else list(getattr(component, "privileged", None) or [])
    return "simulator" in access_of(names)


def odom_pose(obs: dict) -> np.ndarray:
    """The agent's pose in the odometry frame from its GPS+compass observation."""
    g = obs["gps"]
    return np.array([float(g[0]), float(g[1]), math.pi / 2 + float(obs["compass"])], np.float64)


def rounded(v, nd: int = 3) -> list[float]:
    """A pose or vector as a list of rounded floats (for traces and result lines)."""
    return [round(float(x), nd) for x in np.asarray(v, np.float64).ravel()]


def view_pose(agent_pose, i: int) -> np.ndarray:
    """Pose of panorama view ``i`` (agent pose turned left by 60°·i), same frame as ``agent_pose``."""
    from imaginenav_data.poses import wrap_angle

    p = np.asarray(agent_pose, np.float64)
    return np.array([p[0], p[1], wrap_angle(p[2] + VIEW_STEP * i)], np.float64)


@dataclasses.dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera of every view: HFOV spans the width, square pixels, z-depth in metres."""

    width: int = 128
    height: int = 128
    hfov_deg: float = 79.0
    camera_height: float = 0.88
    depth_range: tuple[float, float] = (0.5, 5.0)

    @property
    def fx(self) -> float:
        return (self.width / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)

    @property
    def fy(self) -> float:
        return self.fx

    @property
    def cx(self) -> float:
        return self.width / 2.0

    @property
    def cy(self) -> float:
        return self.height / 2.0


@dataclasses.dataclass
class Goal:
    """What the episode asks for: a category (ObjectNav) or a goal image (InsINav)."""

    task: str  # "objectnav" | "insinav"
    # e.g. "chair". InsINav: None unless a component declares PRIV_GOAL_CATEGORY (the task gives the
    # goal as an image; its category as text is privileged there)
    category: str | None
    category_index: int | None
    image: np.ndarray | None = None  # InsINav goal image (H, W, 3) uint8
    # InsINav: the goal instance's id (the episode's ``goal_object_id`` = the renderer's instance id).
    # Privileged: only the instance-oracle detector reads it (PRIV_INSTANCE_DETECTOR); None otherwise.
    instance_id: int | None = None
    # where ``category`` came from: "text" (the episode: ObjectNav, or InsINav with PRIV_GOAL_CATEGORY) or
    # "goal-image" (the agent's segmenter read it from the InsINav goal image; no privilege)
    category_source: str = "text"

    def target_words(self) -> str:
        """The target in words for a prompt: "chair", "tv or monitor"; "object" when the category is
        not given (InsINav without PRIV_GOAL_CATEGORY)."""
        if not self.category:
            return "object"
        return self.category.replace("_", " or ") if self.category == "tv_monitor" else self.category.replace("_", " ")


@dataclasses.dataclass
class Option:
    """One candidate direction of a planning cycle (one per panorama view)."""

    index: int  # view index 0..5
    rel: np.ndarray  # (dx, dy, dtheta) in that view's frame, after the depth pull-back
    pose: np.ndarray  # waypoint (x, y, yaw) in the odometry frame
    raw_rel: np.ndarray | None = None  # prediction before the pull-back
    pulled_back: bool = False
    # the imagined view at ``pose`` (filled by nvs): rgb always; depth/semantic/instance when known
    rgb: np.ndarray | None = None
    depth: np.ndarray | None = None
    semantic: np.ndarray | None = None
    instance: np.ndarray | None = None
    hole_fraction: float = 0.0


@dataclasses.dataclass
class Keyframe:
    """A memory keyframe: which step, where, which tier (recent/medium/distant/full/uniform)."""

    step: int
    pose: np.ndarray  # odometry frame
    tier: str
    rgb: np.ndarray | None = None
    embedding: np.ndarray | None = None


@dataclasses.dataclass
class Decision:
    """The planner's answer for one cycle."""

    choice: int  # option index
    reason: str = ""
    latency_s: float = 0.0
    prompt_tokens: int = 0
    completion_tokens: int = 0
    fallback: bool = False  # True when the answer could not be used and a recorded fallback chose
    raw: str | None = None


@dataclasses.dataclass
class Detection:
    """The target seen in the current observation."""

    pixels: int
    position: np.ndarray  # (x, y) in the odometry frame, from the depth at the detection
    distance: float  # metres from the agent
    score: float = 1.0


class Sensors(Protocol):
    """The agent's sensor rig beyond the per-step observation."""

    intrinsics: Intrinsics

    def panorama(self) -> dict:
        """6 views at the current pose: ``rgb`` (6,H,W,3) uint8, ``depth`` (6,H,W) float32 m, and
        ``semantic`` / ``instance`` (6,H,W) int32 only when a component declares a privilege that opens them."""


class Privileged(Protocol):
    """Simulator access a real robot would not have; every use is named in ``privileged``. A
    configuration that declares no privilege opening ``simulator`` gets a handle that raises on any use."""

    def render_odom(self, pose) -> dict:
        """Render the true view at an odometry-frame pose: rgb, depth, semantic, instance."""

    def shortest_path_action(self, goal_xy) -> int | None:
        """The oracle's next action towards an odometry-frame point (None: reached / unreachable)."""


class Agent(Protocol):
    """What the episode runner drives: the ImagineNav++ agent and every baseline."""

    name: str
    privileged: list[str]

    # optional: ``privileged_for(task) -> list[str]``, the privileges on one task (the runner grants
    # exactly these before ``reset``); without it ``privileged`` counts for every task

    def reset(self, goal: Goal, sensors: Sensors, privileged: Privileged | None = None) -> None: ...

    def act(self, obs: dict) -> int: ...

    def episode_info(self) -> dict:
        """Per-episode extras for the result line (planning cycles, keyframes, planner calls, ...)."""
        ...


RenderFn = Callable[[np.ndarray], dict]
Json = dict[str, Any]


# ---------------------------------------------------------------------------------- component tables
@dataclasses.dataclass(frozen=True)
class Variant:
    """One entry of a component family's table (a plain dict ``name -> Variant`` in the family's module:
    ``imagination.IMAGINATIONS``, ``nvs.NVS_KINDS``, ``memory.MEMORIES``, ``planners.PLANNERS``,
    ``controller.CONTROLLERS``, ``detector.DETECTORS``). The agent factory, validation and the CLI's
    help all read the table, so a new variant is one class and one entry.

    ``factory(**options)`` builds it; ``spec_options(spec)`` gives the options it takes from the run's
    :class:`AgentOptions` (none by default); ``needs`` names the parts built once per agent that it takes
    (``predictor``: the Where2Imagine model, ``encoder``: the memory encoder, ``pointnav``: the
    PointNav checkpoint or runner); ``privileged`` what it uses that a real robot lacks (the names
    above; a component may add task-dependent ones through ``privileged_for``)."""

    factory: Callable[..., Any]
    help: str
    privileged: tuple[str, ...] = ()
    spec_options: Callable[[Any], dict] | None = None
    needs: tuple[str, ...] = ()

    def options(self, spec) -> dict:
        """The factory options this variant takes from ``spec`` (none without ``spec_options``)."""
        return dict(self.spec_options(spec)) if self.spec_options is not None and spec is not None else {}

    def build(self, spec=None, **parts):
        """The component for ``spec``, with the built ``parts`` it needs (others are ignored)."""
        opts = self.options(spec)
        for n in self.needs:
            opts[n] = parts.get(n)
        return self.factory(**opts)


def variants_help(table: dict, extra: str = "") -> str:
    """``"warp, oracle (privileged), none"`` for ``--help``: the table's names in order, privileged marked."""
    names = [f"{k} (privileged)" if v.privileged else k for k, v in table.items()]
    return ", ".join(names) + (f", {extra}" if extra else "")


def choose_variant(table: dict, kind: str, option: str, extra: str = ""):
    """``table[kind]``, or a one-line error naming the option and the choices."""
    if kind in table:
        return table[kind]
    from imaginenav_data.errors import UserError

    raise UserError(f"{option} {kind!r}: choose one of {', '.join(table)}" + (f" or {extra}" if extra else ""))


VLM_SERVERS = ("auto", "openai", "vllm", "ollama", "sglang")


@dataclasses.dataclass
class VLMOptions:
    """The vlm planner's options (the CLI's ``--vlm-*``; :class:`~imaginenav_eval.agent.planners.VLMPlanner`
    takes them as keyword arguments). Only the options given are kept (:meth:`to_json`), so a run's
    digest covers what was set and nothing else. :meth:`validate` gives one-line errors."""

    base_url: str | None = None
    server: str | None = None  # auto | openai | vllm | ollama | sglang (request shapes differ)
    model: str | None = None
    api_key_env: str | None = None  # the NAME of the variable (default: OPENAI_API_KEY for OpenAI's host only)
    images: str | None = None  # stitched | separate
    single_image: str | bool | None = None  # "auto" | True | False
    json_mode: str | None = None  # auto | schema | none
    max_calls: int | None = None  # the run's call budget
    timeout_s: float | None = None
    prompt_file: str | None = None
    rate_limit: float | None = None  # requests per second, for the whole run
    retries: int | None = None  # per request (Python API; the CLI keeps the client's default)

    @classmethod
    def from_json(cls, d: dict | None) -> "VLMOptions":
        from imaginenav_data.errors import UserError

        d = dict(d or {})
        known = {f.name for f in dataclasses.fields(cls)}
        extra = sorted(set(d) - known)
        if extra:
            raise UserError(f"vlm options: unknown {', '.join(extra)} (known: {', '.join(sorted(known))})")
        return cls(**d)

    def to_json(self) -> dict:
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None}

    def __bool__(self) -> bool:
        return bool(self.to_json())

    def validate(self) -> None:
        """One-line errors naming the CLI option."""
        import re
        from pathlib import Path

        from imaginenav_data.errors import UserError

        if self.single_image not in (None, "auto", True, False):
            raise UserError(f"--vlm-single-image {self.single_image!r}: choose auto, on or off")
        if self.single_image is True and self.images == "separate":
            raise UserError("--vlm-single-image on: puts every image into one, so it needs --vlm-images stitched")
        if self.images is not None and self.images not in ("stitched", "separate"):
            raise UserError(f"--vlm-images {self.images!r}: choose stitched or separate")
        if self.server is not None and self.server not in VLM_SERVERS:
            raise UserError(f"--vlm-server {self.server!r}: choose {', '.join(VLM_SERVERS[:-1])} or {VLM_SERVERS[-1]}")
        if self.json_mode is not None and self.json_mode not in ("auto", "schema", "none"):
            raise UserError(f"--vlm-json {self.json_mode!r}: choose auto, schema or none")
        if self.rate_limit is not None and not self.rate_limit > 0:
            raise UserError(f"--vlm-rate {self.rate_limit}: must be a positive number of requests per second")
        if self.api_key_env is not None and not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", self.api_key_env):
            # not echoed: it may be the key itself, given by mistake
            raise UserError("--vlm-api-key-env: give the NAME of the environment variable holding the key "
                            "(letters, digits, _), not the key")
        if self.max_calls is not None and self.max_calls < 0:
            raise UserError(f"--vlm-max-calls {self.max_calls}: must be >= 0")
        if self.prompt_file is not None and not Path(self.prompt_file).is_file():
            raise UserError(f"{self.prompt_file}: no such prompt template file")


@dataclasses.dataclass
class AgentOptions:
    """Every option of an agent run; one row of an ablation. Saved in every result.

    ``agent``: ``imaginenav`` (the framework) or a baseline (``random``, ``fbe``).
    Component options follow the paper's ablation rows (see each module).
    """

    agent: str = "imaginenav"
    imagination: str = "where2imagine"  # where2imagine | uniform | none
    nvs: str = "warp"  # oracle | warp | none | module:callable
    memory: str = "global"  # none | full | uniform | global | incremental
    memory_encoder: str = "w2i"  # w2i | stats | PATH to local DINOv2 weights
    planner: str = "offline"  # offline | vlm | random
    controller: str = "geometric"  # learned | geometric | oracle
    # auto (semantic for ObjectNav, sift for InsINav) | semantic | sift | instance-oracle | learned (the segmenter)
    # | matcher (InsINav: the learned instance matcher)
    detector: str = "auto"
    w2i: str | None = None  # Where2Imagine checkpoint (run folder or .safetensors)
    pointnav: str | None = None  # PointNav checkpoint (run folder or .safetensors)
    cycle_steps: int = 11  # the T-step rule: steps the controller gets per sub-goal
    uniform_distance: float = 2.0  # metres, for imagination uniform / none
    vlm: VLMOptions = dataclasses.field(default_factory=VLMOptions)  # the vlm planner's (a dict is converted)
    seed: int = 0
    # "tau_r,tau_m,tau_d" for the uniform/global/incremental memory (None: the paper's 0.8/0.73/0.6;
    # fit your encoder's with `imaginenav memory calibrate`); the values, not a file, so the run's
    # digest covers them
    memory_thresholds: str | None = None
    # the offline planner's inputs: "full" (all it can use) or "vlm" (only what the VLM planner is shown)
    planner_inputs: str = "full"
    # the perception segmenter (run folder or .safetensors) for --detector learned / --planner-semantics learned
    perception: str | None = None
    # the offline planner's semantic maps of the imagined views: "truth" (privileged) or "learned" (the segmenter's)
    planner_semantics: str = "truth"
    # the learned detector's rule "MIN_PIXELS_AT_128,MIN_CONFIDENCE" (None: 50,0.5); the values, not a file
    perception_rule: str | None = None
    # the InsINav instance matcher (run folder or .safetensors) for --detector matcher (and learned on InsINav)
    matcher: str | None = None
    # its rule "MIN_PIXELS_AT_128,MIN_SIMILARITY,CONFIRM" (None: 30,0.75,2); the values, not a file
    matcher_rule: str | None = None
    # what the offline planner's target term counts: "category" or "instance" (InsINav with the matcher: the
    # components the matcher takes for the goal instance)
    planner_target: str = "category"
    # the offline planner's checked targets: "auto" (InsINav), "on" (every task) or "off"
    planner_checked: str = "auto"

    def __post_init__(self) -> None:
        if not isinstance(self.vlm, VLMOptions):
            self.vlm = VLMOptions.from_json(self.vlm)

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["vlm"] = self.vlm.to_json()  # only the options given (what the CLI always wrote)
        if d.get("memory_thresholds") is None:  # absent = the paper's: older runs keep their digest
            d.pop("memory_thresholds", None)
        if d.get("planner_inputs") == "full":  # absent = full, as before the option: older runs keep their digest
            d.pop("planner_inputs", None)
        # absent = no learned perception, as before the options: older runs keep their digest
        for k, default in (("perception", None), ("planner_semantics", "truth"), ("perception_rule", None),
                           ("matcher", None), ("matcher_rule", None), ("planner_target", "category"),
                           ("planner_checked", "auto")):
            if d.get(k) == default:
                d.pop(k, None)
        return d
