"""High-level planner: pick one of the imagined options, seeing the goal and the memory keyframes.

The paper's planner (Section "High-level Planning") shows a VLM the imagined views of the six
candidate waypoints, the memory keyframes and the goal, and asks for ``{"Reason": ..., "Choice": ...}``.
Three planners share one interface (:class:`~imaginenav_eval.agent.planners.base.Planner`), one module
each, and one table (:data:`PLANNERS`) that the agent factory, validation and ``--help`` read:

* ``vlm`` (:class:`VLMPlanner`): any OpenAI-compatible chat-completions server (OpenAI, vLLM, SGLang,
  Ollama) through :mod:`imaginenav_eval.agent.vlm`; the prompt is an editable template file
  (``prompts/objectnav.txt``, ``prompts/insinav.txt``). Sees only images: no privileged information
  (unless ``fallback="offline"``, which is then declared).
* ``offline`` (:class:`OfflinePlanner`, the default; no network): scores each imagined view from its
  **ground-truth semantic map** (privileged: :data:`PRIV_OFFLINE_PLANNER`), or with
  ``semantics="learned"`` from the perception segmenter's prediction on the imagined RGB (not
  privileged; :mod:`imaginenav_eval.agent.perception`): the target visible, then
  a co-occurrence prior (:mod:`imaginenav_eval.agent.cooccurrence`), open space from the imagined
  depth, and novelty against the memory keyframes.
* ``random`` (:class:`RandomPlanner`): a seeded uniform choice, for the ablations.

Each planner names what it reads in ``inputs()`` (in every result's ``info.planner.inputs`` and the
summary's ``planner_inputs``): the offline planner reads more than the VLM is shown (imagined depth,
every keyframe's embedding, the keyframes' poses) unless made with ``inputs="vlm"``.

``Decision.choice`` is the chosen option's ``Option.index`` (its panorama view index, 0..5); the VLM
sees the options labelled 1..n in list order. Details and options: ``docs/planner.md``.
"""

from __future__ import annotations

from imaginenav_eval.agent.planners.base import MAX_MEMORY, Planner, memory_subset
from imaginenav_eval.agent.planners.offline import INPUT_SETS, OfflinePlanner
from imaginenav_eval.agent.planners.random import RandomPlanner
from imaginenav_eval.agent.planners.vlm import PromptTemplate, VLMPlanner
from imaginenav_eval.agent.types import PRIV_OFFLINE_PLANNER, Variant, choose_variant

__all__ = ["INPUT_SETS", "MAX_MEMORY", "PLANNERS", "OfflinePlanner", "Planner", "PromptTemplate", "RandomPlanner",
           "VLMPlanner", "make_planner", "memory_subset"]


def _offline_options(spec) -> dict:
    sem = getattr(spec, "planner_semantics", "truth")
    return {"seed": spec.seed, **({"inputs": spec.planner_inputs} if spec.planner_inputs != "full" else {}),
            **({"semantics": sem} if sem != "truth" else {}),
            **({"target": spec.planner_target} if getattr(spec, "planner_target", "category") != "category" else {}),
            **({"checked": spec.planner_checked} if getattr(spec, "planner_checked", "auto") != "auto" else {})}


def _vlm_options(spec) -> dict:
    return {"seed": spec.seed, **spec.vlm.to_json()}


def _seed(spec) -> dict:
    return {"seed": spec.seed}


# the family's table (see :class:`imaginenav_eval.agent.types.Variant`)
PLANNERS = {
    "offline": Variant(OfflinePlanner, "scores the imagined views' semantic maps (no network; privileged unless "
                       "--planner-semantics learned)",
                       privileged=(PRIV_OFFLINE_PLANNER,), spec_options=_offline_options, needs=("segmenter",)),
    "vlm": Variant(VLMPlanner, "any OpenAI-compatible VLM server (the paper's planner)", spec_options=_vlm_options),
    "random": Variant(RandomPlanner, "a seeded uniform choice", spec_options=_seed),
}


def make_planner(kind: str, **opts) -> Planner:
    """A planner by name (:data:`PLANNERS`); bad options raise ``UserError``."""
    from imaginenav_data.errors import UserError

    v = choose_variant(PLANNERS, kind, "--planner")
    try:
        return v.factory(**opts)
    except TypeError as exc:  # an option the planner does not have
        raise UserError(f"--planner {kind}: {exc}".replace("__init__() ", "")) from None
    except UserError:
        raise
    except ValueError as exc:
        raise UserError(f"--planner {kind}: {exc}") from None
