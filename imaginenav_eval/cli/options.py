"""The CLI pieces every command shares, declared once: the progress flag, the image-size check, the
agent's flags (``eval`` and ``eval ablation`` take the same ones, with the same help), and the help
of the component options, read from the component families' tables when help is shown (so a new
table entry appears in ``--help`` with no other edit, and ``imaginenav --help`` imports none of them).
"""

from __future__ import annotations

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


def perception_preset(preset: str, detector: str, planner_semantics: str) -> tuple[str, str]:
    """``--perception-preset``: (detector, planner semantics). ``learned`` sets both to learned; a detector
    other than auto given with it is a one-line error."""
    from imaginenav_data.errors import UserError

    if preset == "truth":
        return detector, planner_semantics
    if preset != "learned":
        raise UserError(f"--perception-preset {preset!r}: choose truth or learned")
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
