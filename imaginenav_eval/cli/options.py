"""The CLI pieces every command shares, declared once: the progress flag, the image-size check, the
agent's flags (``eval`` and ``eval ablation`` take the same ones, with the same help), and the help
of the component options, read from the component families' tables when help is shown (so a new
table entry appears in ``--help`` with no other edit, and ``imaginenav --help`` imports none of them).
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer
from typer.core import TyperCommand, TyperGroup

# ------------------------------------------------------------------------------------------ progress
PROGRESS = typer.Option("--progress/--no-progress", help="Progress bars (default: when stderr is a terminal).",
                        show_default=False)
Progress = Annotated[Optional[bool], PROGRESS]


def progress_flag(flag: Optional[bool]) -> bool:
    """``--progress/--no-progress``; unset: on when stderr is a terminal."""
    return sys.stderr.isatty() if flag is None else flag


# ------------------------------------------------------------------------------------------ sizes
def check_size(size: int, option: str = "--size", lo: int = 16, hi: int = 1024) -> None:
    """An image size in pixels within ``lo..hi``, or a one-line error naming the option."""
    from imaginenav_data.errors import UserError

    if not lo <= size <= hi:
        raise UserError(f"{option} {size}: choose {lo}..{hi} pixels")


# ------------------------------------------------------------------------------ component tables
# option name -> (module, table, what else the option takes); "{choices}" in an option's help is
# replaced by the table's entries (privileged ones marked) when the help is shown
FAMILIES = {
    "agent": ("imaginenav_eval.agents", "AGENTS", ""),
    "imagination": ("imaginenav_eval.agent.imagination", "IMAGINATIONS", ""),
    "nvs": ("imaginenav_eval.agent.nvs", "NVS_KINDS", "or module:callable (a plugin: docs/nvs.md)"),
    "memory": ("imaginenav_eval.agent.memory", "MEMORIES", ""),
    "planner": ("imaginenav_eval.agent.planners", "PLANNERS", ""),
    "controller": ("imaginenav_eval.agent.controller", "CONTROLLERS", ""),
    "detector": ("imaginenav_eval.agent.detector", "DETECTORS", ""),
}


def _fill_table_help(command) -> None:
    import importlib

    from imaginenav_eval.agent.types import variants_help

    for p in command.params:
        fam = FAMILIES.get(p.name)
        if fam is None or "{choices}" not in (p.help or ""):
            continue
        table = getattr(importlib.import_module(fam[0]), fam[1])
        p.help = p.help.replace("{choices}", variants_help(table, fam[2]))


class TableHelpGroup(TyperGroup):
    """A command group whose component options list their tables' entries in ``--help``."""

    def format_help(self, ctx, formatter):
        _fill_table_help(self)
        return super().format_help(ctx, formatter)


class TableHelpCommand(TyperCommand):
    """A command whose component options list their tables' entries in ``--help``."""

    def format_help(self, ctx, formatter):
        _fill_table_help(self)
        return super().format_help(ctx, formatter)


# ------------------------------------------------------------------------------------ agent flags
Agent = Annotated[str, typer.Option("--agent", help="The agent: {choices}.")]
Imagination = Annotated[str, typer.Option("--imagination", help="Imagination: {choices}.")]
NVS = Annotated[str, typer.Option("--nvs", help="Novel-view synthesis: {choices}.")]
Memory = Annotated[str, typer.Option("--memory", help="Memory: {choices}.")]
MemoryEncoder = Annotated[str, typer.Option("--memory-encoder", help="w2i, stats, or a path to local DINOv2 weights.")]
MemoryThresholds = Annotated[Optional[str], typer.Option(
    "--memory-thresholds", help="uniform/global/incremental memory: tau_r,tau_m,tau_d, paper (0.8,0.73,0.6, the "
    "default), or a JSON file from `imaginenav memory calibrate` (fit them to your encoder).")]
Planner = Annotated[str, typer.Option("--planner", help="Planner: {choices}.")]
PlannerInputs = Annotated[str, typer.Option(
    "--planner-inputs", help="offline planner: full (all it can use: imagined depth, every keyframe's embedding, "
    "the keyframes' poses) or vlm (only what the vlm planner is shown, for a like-for-like row).")]
Controller = Annotated[str, typer.Option("--controller", help="Controller: {choices}.")]
Detector = Annotated[str, typer.Option("--detector", help="Detector: {choices}.")]
W2I = Annotated[Optional[Path], typer.Option("--w2i", help="Where2Imagine checkpoint (run folder or .safetensors).")]
PointNav = Annotated[Optional[Path], typer.Option("--pointnav",
                                                  help="PointNav checkpoint (run folder or .safetensors) for "
                                                  "--controller learned; default: the bundled policy "
                                                  "(imaginenav_eval/models/pointnav-grid-v1).")]
CycleSteps = Annotated[int, typer.Option("--cycle-steps", help="T-step rule: controller steps per sub-goal.")]
UniformDistance = Annotated[float, typer.Option("--uniform-distance",
                                                help="Metres ahead for --imagination uniform/none.")]
Seed = Annotated[int, typer.Option("--seed", help="Agent seed (each episode is seeded from it and its ids).")]

# ------------------------------------------------------------------------------------- VLM flags
VlmUrl = Annotated[Optional[str], typer.Option(
    "--vlm-url", help="vlm planner: OpenAI-compatible base URL, e.g. http://localhost:8000/v1.")]
VlmServer = Annotated[Optional[str], typer.Option(
    "--vlm-server", help="vlm planner: auto, openai, vllm, ollama, or sglang (request shapes differ).")]
VlmModel = Annotated[Optional[str], typer.Option("--vlm-model", help="vlm planner: model name.")]
VlmApiKeyEnv = Annotated[Optional[str], typer.Option(
    "--vlm-api-key-env", help="vlm planner: NAME of the environment variable holding the API key (its value is "
    "never saved). Default: OPENAI_API_KEY for https://api.openai.com only, no key for any other server.")]
VlmImages = Annotated[Optional[str], typer.Option("--vlm-images", help="vlm planner: stitched or separate.")]
VlmSingleImage = Annotated[Optional[str], typer.Option(
    "--vlm-single-image", help="vlm planner: auto, on, or off: options, goal image and memory in ONE image per "
    "request (for servers that take one image). auto: on for vllm and ollama, and from the first refusal of "
    "several images on.")]
VlmJson = Annotated[Optional[str], typer.Option("--vlm-json",
                                                help="vlm planner: JSON enforcement auto, schema, or none.")]
VlmMaxCalls = Annotated[Optional[int], typer.Option("--vlm-max-calls", help="vlm planner: call budget for the run.")]
VlmTimeout = Annotated[Optional[float], typer.Option("--vlm-timeout", help="vlm planner: seconds per request.")]
VlmPrompt = Annotated[Optional[Path], typer.Option("--vlm-prompt", help="vlm planner: prompt template file.")]
VlmRate = Annotated[Optional[float], typer.Option("--vlm-rate",
                                                  help="vlm planner: at most this many requests per second.")]

# ----------------------------------------------------------------------------- perception flags
Perception = Annotated[Optional[Path], typer.Option(
    "--perception", help="Perception segmenter checkpoint (imaginenav train perception; run folder or .safetensors) "
    "for --detector learned and --planner-semantics learned.")]
PerceptionPreset = Annotated[str, typer.Option(
    "--perception-preset", help="truth (the simulator's label maps: privileged) or learned: --detector learned and "
    "--planner-semantics learned together (the segmenter of --perception; no privileged perception).")]
PlannerSemantics = Annotated[str, typer.Option(
    "--planner-semantics", help="offline planner: the imagined views' semantic maps from the simulator's labels "
    "(truth: privileged) or from the segmenter on the imagined RGB (learned, one batch per cycle; --perception).")]
PerceptionRule = Annotated[Optional[str], typer.Option(
    "--perception-rule", help="--detector learned: MIN_PIXELS,MIN_CONFIDENCE (pixels at 128x128, scaled with the "
    "image; default 50,0.5) or the rule.json of `imaginenav eval perception --tune` (chosen on grid-train).")]


Matcher = Annotated[Optional[Path], typer.Option(
    "--matcher", help="InsINav instance matcher checkpoint (imaginenav train matcher) for --detector matcher, and "
    "for --detector learned / --perception-preset learned on InsINav episodes (without it they use SIFT there).")]
MatcherRule = Annotated[Optional[str], typer.Option(
    "--matcher-rule", help="--matcher: MIN_PIXELS,MIN_SIMILARITY[,CONFIRM] (proposal pixels at 128x128, cosine "
    "similarity to the goal crop, consecutive steps; default 30,0.75,2) or the rule.json of `imaginenav eval "
    "matcher --tune` (chosen on grid-train).")]

PlannerTarget = Annotated[str, typer.Option(
    "--planner-target", help="offline planner with --planner-semantics learned: what its target term counts: "
    "category (every goal-category pixel of an imagined view) or instance (InsINav with the matcher: only the "
    "components the matcher takes for the goal instance count in full, look-alikes at 0.3).")]

PlannerChecked = Annotated[str, typer.Option(
    "--planner-checked", help="offline planner: goal-category objects the agent already walked up to without the "
    "detector firing stop counting in its target term: auto (InsINav, where a same-category object is a "
    "look-alike; not ObjectNav, where any instance is a goal), on (every task) or off (the planner before "
    "this option).")]


def perception_preset(preset: str, detector: str, planner_semantics: str) -> tuple[str, str]:
    """``--perception-preset``: (detector, planner semantics). ``learned`` sets both to learned; a detector
    other than auto given with it is a one-line error."""
    from imaginenav_data.errors import UserError

    if preset == "truth":
        return detector, planner_semantics
    if preset != "learned":
        raise UserError(f"--perception-preset {preset!r}: choose truth or learned")
    if detector == "matcher":  # InsINav runs: the matcher is the learned detector there
        return "matcher", "learned"
    if detector not in ("auto", "learned"):
        raise UserError(f"--perception-preset learned: sets --detector learned, but --detector is {detector}")
    return "learned", "learned"


def vlm_options(planner: str, *, url=None, server=None, model=None, api_key_env=None, images=None,
                single_image=None, json_mode=None, max_calls=None, timeout=None, prompt=None, rate=None):
    """The ``--vlm-*`` flags as validated :class:`~imaginenav_eval.agent.types.VLMOptions` (given to a
    planner other than vlm: a one-line error)."""
    from imaginenav_data.errors import UserError
    from imaginenav_eval.agent.types import VLMOptions

    if single_image is not None and single_image not in ("auto", "on", "off"):
        raise UserError(f"--vlm-single-image {single_image!r}: choose auto, on or off")
    opts = VLMOptions(base_url=url, server=server, model=model, api_key_env=api_key_env, images=images,
                      single_image={"auto": "auto", "on": True, "off": False}.get(single_image), json_mode=json_mode,
                      max_calls=max_calls, timeout_s=timeout, prompt_file=str(prompt) if prompt else None,
                      rate_limit=rate)
    if opts and planner != "vlm":
        raise UserError(f"--vlm-*: options of the vlm planner, but --planner is {planner!r}")
    opts.validate()
    return opts


def pointnav_for(controller, pointnav):
    """The PointNav checkpoint a run uses: --pointnav, or for --controller learned without it the bundled
    policy (:func:`imaginenav_eval.models.bundled_pointnav`), so the default agent needs no training step.
    ``controller`` may be one name or several (``bench eval``)."""
    names = (controller,) if isinstance(controller, str) else tuple(controller or ())
    if pointnav is None and "learned" in names:
        from imaginenav_eval.models import bundled_pointnav

        return bundled_pointnav()
    return pointnav


# ------------------------------------------------------------------------------------ noise flags
NOISE_PANEL = "Simulator noise"


@dataclasses.dataclass
class NoiseArgs:
    """The noise flags as given (None: the preset's); :meth:`build` validates them (one-line errors)."""

    preset: str = "none"
    depth: Optional[str] = None
    depth_multiplier: Optional[float] = None
    rgb: Optional[float] = None
    actuation: Optional[str] = None
    actuation_multiplier: Optional[float] = None
    sliding: Optional[bool] = None
    odometry: Optional[str] = None
    odometry_sigma: Optional[str] = None
    preset_option: str = "--noise"

    def build(self):
        from imaginenav_eval.sim.noise import noise_options

        return noise_options(self.preset, depth=self.depth, depth_multiplier=self.depth_multiplier, rgb=self.rgb,
                             actuation=self.actuation, actuation_multiplier=self.actuation_multiplier,
                             sliding=self.sliding, odometry=self.odometry, odometry_sigma=self.odometry_sigma,
                             preset_option=self.preset_option)


def _noise_params(preset_option: str, preset_help: str) -> list:
    P = inspect.Parameter

    def opt(name, ann, default, *decls, help):
        return P(name, P.POSITIONAL_OR_KEYWORD, default=default,
                 annotation=Annotated[ann, typer.Option(*decls, help=help, rich_help_panel=NOISE_PANEL,
                                                        show_default=default is not None)])

    return [
        opt("noise_preset", str, "none", preset_option, help=preset_help),
        opt("depth_noise", Optional[str], None, "--depth-noise", help=(
            "Depth noise model: none or redwood-like (Habitat's Redwood idea without its distortion table: the "
            "depth read from a pixel jittered by 0.25 px x multiplier, disparity 35.130/d plus Gaussian noise of "
            "0.027778 x multiplier, quantised to 1/8, back to depth; readings at the far limit dropped to 0, "
            "invalid). Default: the preset's.")),
        opt("depth_noise_multiplier", Optional[float], None, "--depth-noise-multiplier", help=(
            "Scales the depth noise's jitter and disparity noise (>= 0; default: the preset's, 1).")),
        opt("rgb_noise", Optional[float], None, "--rgb-noise", help=(
            "Gaussian RGB noise: its standard deviation on the 0-1 scale, clipped, back to uint8 (0: off; Habitat "
            "uses 0.1-0.2). Default: the preset's.")),
        opt("actuation_noise", Optional[str], None, "--actuation-noise", help=(
            "Actuation noise model: none or locobot (truncated-Gaussian errors on each move's and turn's forward, "
            "lateral and rotation components: habitat-sim's LoCoBot ILQR tables of pyrobot_noisy_controls). "
            "Default: the preset's.")),
        opt("actuation_noise_multiplier", Optional[float], None, "--actuation-noise-multiplier", help=(
            "Scales the actuation errors (>= 0; default: the preset's, 1; pointnav-2020: 0.5).")),
        opt("sliding", Optional[bool], None, "--sliding/--no-sliding", help=(
            "--no-sliding: a move into an obstacle leaves the agent where it was instead of sliding along the "
            "wall (Habitat's 2020 PointNav challenge). Default: the preset's (sliding with none).")),
        opt("odometry", Optional[str], None, "--odometry", help=(
            "What the agent's GPS+compass report: true (the true pose: default), dead-reckoning (the commanded "
            "actions integrated, 0.25 m and 30 deg each: drifts under actuation noise and collisions), or drift "
            "(the true pose plus a random walk of --odometry-sigma). Not with components that drive by the "
            "true pose (--agent oracle, --controller oracle). Metrics always use the true pose.")),
        opt("odometry_sigma", Optional[str], None, "--odometry-sigma", help=(
            "--odometry drift: POS,YAW: the drift's standard deviation after 1 m travelled (metres) and after "
            "1 rad turned (radians), growing as the square root (default 0.05,0.05; one number: both).")),
    ]


_NOISE_NAMES = {"noise_preset": "preset", "depth_noise": "depth", "depth_noise_multiplier": "depth_multiplier",
                "rgb_noise": "rgb", "actuation_noise": "actuation",
                "actuation_noise_multiplier": "actuation_multiplier", "sliding": "sliding", "odometry": "odometry",
                "odometry_sigma": "odometry_sigma"}
NOISE_PRESET_HELP = ("Simulator noise preset: none (the noise-free simulator) or pointnav-2020 (close to Habitat's "
                     "2020 PointNav challenge: redwood-like depth x1, Gaussian RGB 0.1, LoCoBot actuation x0.5, no "
                     "sliding). The options below override its parts. Seeded per episode from the run's seed.")


def noise_flags(preset_option: str = "--noise", preset_help: str = NOISE_PRESET_HELP):
    """Adds the simulator-noise options (``--noise PRESET`` or ``preset_option``, ``--depth-noise`` ...
    ``--odometry-sigma``; one help panel) to a command; it receives them as ``noise_args``, a
    :class:`NoiseArgs` whose ``build()`` gives the validated NoiseOptions (call it inside ``cli_errors``)."""

    def deco(fn):
        sig = inspect.signature(fn)
        extra = _noise_params(preset_option, preset_help)
        params = [p for p in sig.parameters.values() if p.name != "noise_args"]
        at = next((i for i, p in enumerate(params) if p.name == "progress"), len(params))
        params = params[:at] + extra + params[at:]

        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            vals = {_NOISE_NAMES[k]: kwargs.pop(k) for k in list(kwargs) if k in _NOISE_NAMES}
            kwargs["noise_args"] = NoiseArgs(preset_option=preset_option, **vals)
            return fn(*args, **kwargs)

        wrapper.__signature__ = sig.replace(parameters=params)
        ann = {k: v for k, v in getattr(fn, "__annotations__", {}).items() if k != "noise_args"}
        ann.update({p.name: p.annotation for p in extra})
        wrapper.__annotations__ = ann
        return wrapper

    return deco
