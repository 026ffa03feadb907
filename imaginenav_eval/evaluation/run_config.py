"""A run's configuration: the agent spec's choices (read from the component tables), its validation,
the checkpoints it names, and :class:`RunOptions` (what the run folder's digest covers)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path

from imaginenav_data.errors import UserError, first_line


def choices() -> dict:
    """Every option's values, read from the component families' tables (live: an entry added to a
    table is a choice at once)."""
    from imaginenav_eval.agent.controller import CONTROLLERS
    from imaginenav_eval.agent.detector import DETECTORS
    from imaginenav_eval.agent.imagination import IMAGINATIONS
    from imaginenav_eval.agent.memory import MEMORIES
    from imaginenav_eval.agent.nvs import NVS_KINDS
    from imaginenav_eval.agent.planners import PLANNERS
    from imaginenav_eval.agents import AGENTS

    return {
        "agent": tuple(AGENTS),
        "imagination": tuple(IMAGINATIONS),
        "nvs": tuple(NVS_KINDS),  # or module:callable
        "memory": tuple(MEMORIES),
        "planner": tuple(PLANNERS),
        "controller": tuple(CONTROLLERS),
        "detector": tuple(DETECTORS),
        "memory_encoder": ("w2i", "stats"),  # or a path to local DINOv2 weights
    }



@dataclasses.dataclass
class RunOptions:
    """Everything that decides an episode's outcome (the digest covers exactly this)."""

    spec: dict  # AgentOptions.to_json()
    source: dict  # where the episodes come from (file + sha256, split, seeds; task filter)
    size: int = 128
    max_steps: int = 500
    shard: tuple[int, int] | None = None  # (i, n), 0 <= i < n
    # the simulator's noise (NoiseOptions.to_json()); None: none, and then not in the JSON at all, so a
    # noise-free run's config (and digest) is what it was before noise existed
    noise: dict | None = None

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["shard"] = list(self.shard) if self.shard else None
        if not self.noise:
            d.pop("noise")
        return d

    def noise_options(self):
        from imaginenav_eval.sim.noise import NoiseOptions

        return NoiseOptions.from_json(self.noise)

    def digest(self, with_shard: bool = True) -> str:
        d = self.to_json()
        if not with_shard:
            d["shard"] = None
        return hashlib.sha256(json.dumps(d, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def parse_shard(text: str | None) -> tuple[int, int] | None:
    """``"i/n"`` with 0 <= i < n (Slurm's 0-based array index), e.g. ``--shard 0/4``."""
    if text is None:
        return None
    import re

    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", text)
    if not m:
        raise UserError(f"--shard {text!r}: expected I/N with 0 <= I < N, e.g. 0/4")
    i, n = int(m.group(1)), int(m.group(2))
    if n < 1 or not 0 <= i < n:
        raise UserError(f"--shard {text!r}: need 0 <= I < N (shards are numbered from 0, like Slurm array ids)")
    return (i, n)


def validate_spec(spec) -> None:
    """One-line errors for unknown option values (before anything starts)."""
    names = {"agent": "--agent", "imagination": "--imagination", "nvs": "--nvs", "memory": "--memory",
             "planner": "--planner", "controller": "--controller", "detector": "--detector",
             "memory_encoder": "--memory-encoder"}
    allowed = choices()
    for field, opt in names.items():
        v = getattr(spec, field)
        if v in allowed[field]:
            continue
        if field == "nvs" and ":" in v:
            from imaginenav_eval.agent.nvs import load_plugin

            load_plugin(v)  # the import the NVS will make: a one-line error if it fails
            continue
        if field == "memory_encoder" and Path(v).exists():
            continue
        extra = {"nvs": " or module:callable", "memory_encoder": " or a path to local DINOv2 weights"}.get(field, "")
        raise UserError(f"{opt} {v!r}: choose one of {', '.join(allowed[field])}{extra}")
    if spec.cycle_steps < 1:
        raise UserError(f"--cycle-steps {spec.cycle_steps}: must be at least 1")
    if not (spec.uniform_distance > 0 and math.isfinite(spec.uniform_distance)):
        raise UserError(f"--uniform-distance {spec.uniform_distance}: must be a positive number of metres")
    if spec.seed < 0:
        raise UserError(f"--seed {spec.seed}: seeds are non-negative integers")
    if spec.planner_inputs not in ("full", "vlm"):
        raise UserError(f"--planner-inputs {spec.planner_inputs!r}: choose full or vlm")
    if spec.planner_inputs != "full" and spec.planner != "offline":
        raise UserError(f"--planner-inputs {spec.planner_inputs}: an option of the offline planner "
                        f"(--planner is {spec.planner})")
    if spec.agent == "imaginenav":
        from imaginenav_eval.agent.imagination import IMAGINATIONS

        imag = IMAGINATIONS.get(spec.imagination)
        if imag is not None and "predictor" in imag.needs and not spec.w2i:
            raise UserError(f"--w2i: --imagination {spec.imagination} needs a Where2Imagine checkpoint "
                            "(imaginenav train where2imagine), or choose --imagination uniform|none")
        if not spec.w2i and spec.memory != "none" and spec.memory_encoder == "w2i":
            raise UserError("--w2i: --memory-encoder w2i (the default) embeds with the Where2Imagine backbone and "
                            "needs its checkpoint, or choose --memory-encoder stats or a DINOv2 path")
        if spec.controller == "learned" and not spec.pointnav:
            raise UserError("--pointnav: --controller learned needs a PointNav checkpoint "
                            "(imaginenav train pointnav), or choose --controller geometric|oracle")
    _validate_perception(spec)
    for opt, path, kind in (("--w2i", spec.w2i, "where2imagine"), ("--pointnav", spec.pointnav, "pointnav"),
                            ("--perception", spec.perception, "perception"),
                            ("--matcher", getattr(spec, "matcher", None), "matcher")):
        if path:
            check_checkpoint(path, kind, opt)
    if spec.perception:
        from imaginenav_eval.agent.perception import check_classes
        from imaginenav_train.checkpoints import read_checkpoint_meta

        where, meta = read_checkpoint_meta(spec.perception, kind="perception")
        check_classes(meta["config"].get("classes"), f"--perception {spec.perception}")
    if spec.agent == "imaginenav" and spec.imagination == "uniform-w2i" and spec.w2i:
        check_predicted_distance(spec.w2i)


def _offline_planner_only(flag: str, value, spec) -> None:
    """``flag value`` is an option of the framework's offline planner: a one-line error for another agent or planner."""
    if not (spec.agent == "imaginenav" and spec.planner == "offline"):
        raise UserError(f"{flag} {value}: an option of the offline planner "
                        f"(--agent {spec.agent}, --planner {spec.planner})")


def _validate_perception(spec) -> None:
    """The learned-perception options: a checkpoint exactly when something uses it, a valid rule."""
    from imaginenav_eval.agent.perception import needs_perception, parse_rule

    if spec.planner_semantics not in ("truth", "learned"):
        raise UserError(f"--planner-semantics {spec.planner_semantics!r}: choose truth or learned")
    if spec.planner_semantics != "truth":
        _offline_planner_only("--planner-semantics", spec.planner_semantics, spec)
    matcher = getattr(spec, "matcher", None)
    from imaginenav_eval.agent.planners.offline import CHECKED, TARGETS

    checked = getattr(spec, "planner_checked", "auto")
    if checked not in CHECKED:
        raise UserError(f"--planner-checked {checked!r}: choose auto, on or off")
    if checked != "auto":
        _offline_planner_only("--planner-checked", checked, spec)
    target = getattr(spec, "planner_target", "category")
    if target not in TARGETS:
        raise UserError(f"--planner-target {target!r}: choose category or instance")
    if target == "instance" and not (spec.planner_semantics == "learned" and matcher
                                     and spec.detector in ("matcher", "learned")):
        raise UserError("--planner-target instance: the offline planner's instance target needs "
                        "--planner-semantics learned and the matcher (--detector matcher --matcher CKPT, or "
                        "--perception-preset learned --matcher CKPT)")
    if spec.detector == "matcher" and not matcher:
        raise UserError("--matcher: --detector matcher needs an instance-matcher checkpoint (imaginenav train matcher)")
    if matcher and spec.detector not in ("matcher", "learned"):
        raise UserError(f"--matcher {matcher}: used by --detector matcher (or learned, on InsINav), but --detector is "
                        f"{spec.detector}")
    if getattr(spec, "matcher_rule", None) is not None:
        if not matcher:
            raise UserError("--matcher-rule: the matcher's rule, but no --matcher is given")
        from imaginenav_eval.agent.matcher import parse_match_rule

        parse_match_rule(spec.matcher_rule)
    if needs_perception(spec) and not spec.perception:
        what = {"learned": "--detector learned", "matcher": "--detector matcher (its object proposals)"}.get(
            spec.detector, "--planner-semantics learned")
        raise UserError(f"--perception: {what} needs a perception checkpoint (imaginenav train perception)")
    if spec.perception and not needs_perception(spec):
        raise UserError(f"--perception {spec.perception}: used by --detector learned / matcher and "
                        "--planner-semantics learned (or --perception-preset learned), and this run has none")
    if spec.perception_rule is not None:
        if spec.detector not in ("learned", "matcher"):
            raise UserError(f"--perception-rule: the learned detector's rule, but --detector is {spec.detector}")
        parse_rule(spec.perception_rule)


def check_predicted_distance(path: str) -> float:
    """The mean predicted waypoint distance (m) a Where2Imagine checkpoint recorded on its val pairs, or a
    one-line error naming it (``--imagination uniform-w2i`` walks that far along every view)."""
    from imaginenav_eval.agent.imagination import predicted_distance
    from imaginenav_train.checkpoints import read_checkpoint_meta

    where, meta = read_checkpoint_meta(path, kind="where2imagine")
    dist = predicted_distance(meta["config"])
    if dist is None:
        raise UserError(f"--w2i {path}: {where} records no mean predicted distance (val_pred_distance_m; made "
                        "before it was recorded), which --imagination uniform-w2i needs: retrain it, or use "
                        "--imagination uniform --uniform-distance METRES")
    return float(dist)


def check_checkpoint(path: str, kind: str, option: str) -> None:
    """A missing checkpoint, or one of the other model kind, is a one-line error naming the option."""
    p = Path(path)
    if not p.exists():
        raise UserError(f"{option} {path}: no such checkpoint (a run folder or a .safetensors file)")
    try:
        from imaginenav_train.checkpoints import load_checkpoint
    except ImportError:
        raise UserError(f"{option} {path}: cannot read checkpoints: imaginenav_train.checkpoints is not "
                        "available in this installation") from None
    try:
        load_checkpoint(p, kind)
    except UserError as exc:
        msg = first_line(exc)
        raise UserError(msg if msg.startswith(str(path)) else f"{option} {path}: {msg}") from None


# the privileges of components that drive by the simulator's own state (the agent's TRUE pose and the
# shortest path from it) and read no odometry: noisy odometry cannot apply to them
TRUE_POSE_PRIVILEGES = ("oracle-agent", "oracle-controller")


def true_pose_components(spec) -> list[str]:
    """The spec's components that need the true pose (``--agent oracle``, ``--controller oracle``)."""
    from imaginenav_eval.agent.controller import CONTROLLERS
    from imaginenav_eval.agents import AGENTS

    found = []
    parts = [("--agent", spec.agent, AGENTS.get(spec.agent))]
    if spec.agent == "imaginenav":
        parts.append(("--controller", spec.controller, CONTROLLERS.get(spec.controller)))
    for opt, name, variant in parts:
        priv = tuple(getattr(variant, "privileged", None) or ())
        if any(p.split(" ")[0] in TRUE_POSE_PRIVILEGES for p in priv):
            found.append(f"{opt} {name}")
    return found


def check_noise_for_spec(noise, spec) -> None:
    """Noisy odometry (``--odometry dead-reckoning|drift``) asked of a component that drives by the true pose:
    a one-line error (it would ignore the odometry, so the run would not be what it says)."""
    if noise is None or noise.odometry == "true":
        return
    comps = true_pose_components(spec)
    if comps:
        raise UserError(f"--odometry {noise.odometry}: {comps[0]} drives by the simulator's shortest path from the "
                        "agent's true pose and reads no odometry; use --odometry true with it")


def spec_from_json(d: dict):
    from imaginenav_eval.agent.types import AgentOptions

    fields = {f.name for f in dataclasses.fields(AgentOptions)}
    return AgentOptions(**{k: v for k, v in d.items() if k in fields})


def check_matcher_size(spec, size: int) -> None:
    """``--matcher`` trained on crops of S x S frames (its goal images and views) used at another ``--size``: a
    one-line error before anything runs (its pixel rule and crops are at that scale)."""
    if not getattr(spec, "matcher", None):
        return
    from imaginenav_train.checkpoints import read_checkpoint_meta

    _, meta = read_checkpoint_meta(spec.matcher, kind="matcher")
    frame = meta["config"].get("frame_size")
    if frame and int(frame) != int(size):
        raise UserError(f"--matcher {spec.matcher}: trained on crops of {frame}x{frame} frames (goal images and "
                        f"views), but --size is {size}: evaluate at --size {frame} or record crops at {size} "
                        "(collect-instances --size)")
