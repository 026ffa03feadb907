"""High-level planner: pick one of the imagined options, seeing the goal and the memory keyframes.

The paper's planner (Section "High-level Planning") shows a VLM the imagined views of the six
candidate waypoints, the memory keyframes and the goal, and asks for ``{"Reason": ..., "Choice": ...}``.
Three planners share one interface (:class:`Planner`):

* ``vlm`` (:class:`VLMPlanner`): any OpenAI-compatible chat-completions server (OpenAI, vLLM, SGLang,
  Ollama) through :mod:`imaginenav_eval.agent.vlm`; the prompt is an editable template file
  (``prompts/objectnav.txt``, ``prompts/insinav.txt``). Sees only images: no privileged information
  (unless ``fallback="offline"``, which is then declared).
* ``offline`` (:class:`OfflinePlanner`, the default; no network): scores each imagined view from its
  **ground-truth semantic map** (privileged: :data:`PRIV_OFFLINE_PLANNER`): the target visible, then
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

import dataclasses
import math
import string
import time
from importlib import resources
from pathlib import Path

import numpy as np

from imaginenav_eval.agent.types import (
    PRIV_GOAL_CATEGORY,
    PRIV_OFFLINE_PLANNER,
    VIEW_STEP,
    Decision,
    Goal,
    Keyframe,
    Option,
)

PLANNERS = ("offline", "vlm", "random")
INPUT_SETS = ("full", "vlm")  # the offline planner's inputs: all it can use, or only what the VLM planner is shown
MAX_MEMORY = 12  # keyframes the VLM planner is shown by default (evenly spaced over the memory)


def memory_subset(keyframes: list[Keyframe], max_memory: int) -> list[Keyframe]:
    """The keyframes (with an image) the VLM planner is shown: all, or ``max_memory`` evenly spaced."""
    kfs = [k for k in keyframes if k.rgb is not None]
    if len(kfs) <= max_memory:
        return kfs
    if max_memory == 0:
        return []
    idx = np.unique(np.round(np.linspace(0, len(kfs) - 1, max_memory)).astype(int))
    return [kfs[i] for i in idx]


def make_planner(kind: str, **opts) -> "Planner":
    """A planner by name (``offline`` | ``vlm`` | ``random``); bad options raise ``UserError``."""
    from imaginenav_data.errors import UserError

    classes = {"offline": OfflinePlanner, "vlm": VLMPlanner, "random": RandomPlanner}
    if kind not in classes:
        raise UserError(f"--planner: expected one of {', '.join(PLANNERS)}, got {kind!r}")
    try:
        return classes[kind](**opts)
    except TypeError as exc:  # an option the planner does not have
        raise UserError(f"--planner {kind}: {exc}".replace("__init__() ", "")) from None
    except UserError:
        raise
    except ValueError as exc:
        raise UserError(f"--planner {kind}: {exc}") from None


def _unit(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float64)
    n = np.linalg.norm(x, axis=-1, keepdims=True)
    return x / np.maximum(n, 1e-12)


def _direction_words(index: int) -> str:
    """How view ``index`` (60°·index to the left of the agent's heading) looks, in words."""
    deg = int(round(math.degrees(VIEW_STEP * index))) % 360
    if deg == 0:
        return "straight ahead"
    if deg == 180:
        return "behind you (180 degrees)"
    return f"{deg} degrees to your left" if deg < 180 else f"{360 - deg} degrees to your right"


class Planner:
    """Common bookkeeping: seeded randomness, a per-call log and the run's stats."""

    name = "planner"

    def __init__(self, seed: int = 0):
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
            raise ValueError(f"seed: expected an integer, got {seed!r}")
        self.seed = int(seed)
        self.privileged: list[str] = []
        self.log: list[dict] = []  # one record per choose() call, over the planner's lifetime
        self._n = {"calls": 0, "failures": 0, "fallbacks": 0, "prompt_tokens": 0, "completion_tokens": 0}
        self._lat_sum = 0.0
        self._lat_max = 0.0
        self._lat_max_ep = 0.0
        self._episodes = 0
        self._snap: dict = {}
        self._goal_text = False  # this episode's goal came with its category as text (inputs())

    def reset(self, seed: int | None = None) -> None:
        """A new episode: optionally a new seed; :meth:`stats` counts from here (its ``run`` part goes on)."""
        if seed is not None:
            if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
                raise ValueError(f"seed: expected an integer, got {seed!r}")
            self.seed = int(seed)
        self._snap = self._counters()
        self._lat_max_ep = 0.0
        self._episodes += 1
        self._goal_text = False

    def _counters(self) -> dict:
        """Every additive counter (episode figures are differences of these)."""
        return {**self._n, "latency_s_sum": self._lat_sum}

    def _cost(self, c: dict) -> float:
        return 0.0

    def _rng(self, step: int) -> np.random.Generator:
        # one stream per (seed, step, call of this episode): a decision does not depend on what the
        # planner did in earlier episodes (resume, shards and -j rely on that), yet two calls at one
        # step differ
        ep_call = self._n["calls"] - self._snap.get("calls", 0)
        return np.random.default_rng([self.seed & 0xFFFFFFFF, int(step) & 0xFFFFFFFF, ep_call])

    def choose(self, options: list[Option], keyframes: list[Keyframe], goal: Goal, *, step: int,
               embed=None) -> Decision:
        if not options:
            raise ValueError("planner: no options to choose from")
        self._goal_text = self._goal_text or goal.category is not None
        t0 = time.perf_counter()
        d = self._choose(list(options), list(keyframes or []), goal, step=step, embed=embed)
        lat = time.perf_counter() - t0
        if not d.latency_s:
            d.latency_s = lat
        self._n["calls"] += 1
        self._n["fallbacks"] += int(d.fallback)
        self._n["prompt_tokens"] += d.prompt_tokens
        self._n["completion_tokens"] += d.completion_tokens
        self._lat_sum += d.latency_s
        self._lat_max = max(self._lat_max, d.latency_s)
        self._lat_max_ep = max(self._lat_max_ep, d.latency_s)
        return d

    def _choose(self, options, keyframes, goal, *, step, embed) -> Decision:
        raise NotImplementedError

    def inputs(self) -> list[str]:
        """Names of what the planner reads to decide (``imagined-rgb``, ``keyframe-poses``, ...)."""
        return []

    def preflight(self) -> dict | None:
        """Check the planner's service once before a run (the VLM server); None: nothing to check."""
        return None

    def stats(self) -> dict:
        """Counters since the last :meth:`reset` (the episode; everything if never reset): calls,
        failures, fallbacks, tokens, ``est_cost_usd``, latency sum/mean/max; ``run`` holds the same
        since the planner was made (its lifetime: one thread's share of a run)."""
        cur = self._counters()
        ep = {k: v - self._snap.get(k, 0) for k, v in cur.items()}

        def block(c, lat_max):
            return {**c, "est_cost_usd": self._cost(c), "latency_s_max": lat_max,
                    "latency_s_mean": c["latency_s_sum"] / c["calls"] if c["calls"] else 0.0}

        return {"planner": self.name, **block(ep, self._lat_max_ep), "privileged": list(self.privileged),
                "inputs": self.inputs(), "run": {**block(cur, self._lat_max), "episodes": self._episodes}}


# ---------------------------------------------------------------------------- random

class RandomPlanner(Planner):
    """A seeded uniform choice among the options (the ablations' random planner)."""

    name = "random"

    def _choose(self, options, keyframes, goal, *, step, embed) -> Decision:
        k = int(self._rng(step).integers(len(options)))
        self.log.append({"step": int(step), "choice": int(options[k].index)})
        return Decision(choice=int(options[k].index), reason=f"seeded uniform random choice (seed {self.seed})")


# ---------------------------------------------------------------------------- offline

class OfflinePlanner(Planner):
    """Scores each imagined view; privileged: it reads the views' ground-truth semantic maps.

    score = w_target · target + w_cooc · cooc + w_open · open + w_novel · novelty, where

    * ``target`` = 0 unless the goal category covers at least ``min_target_share`` of the view's
      known pixels, then 1 + min(1, share / 0.05) (1..2): with the default weight 10 a view showing
      the target beats any view that does not; a bigger share wins among those that do;
    * ``cooc`` = noisy-or over the other categories seen at least ``cooc_min_depth`` (2.5 m) away:
      1 − Π(1 − prior(target, c) · p_c), with p_c = min(1, share_c / 0.02) for categories covering at
      least ``min_share`` of the view that far. Nearer objects are in the room the view already shows
      (had the target been there it would be visible); a related object farther away hints at a
      region not explored yet. (On ObjectNav episode starts, one decision over the current views,
      this beat counting every pixel: docs/planner.md has the figures.) Without depth, every pixel counts;
    * ``open`` = mean of the imagined depth normalised to the sensor range over the central third of
      the columns (known pixels only; holes and missing depth give 0.5, no preference);
    * ``novelty`` = 1 − max cosine similarity between the view's embedding and the memory keyframes'
      (only with an ``embed`` callable and keyframes; else 0 for every option);
    * ``unexplored`` = min(1, d / ``unexplored_radius``), d = the distance from the option's waypoint to
      the nearest memory keyframe's pose (odometry: what the agent itself recorded, not privileged); 0 for
      every option without keyframes. A mapless agent that compares views one by one otherwise keeps
      choosing waypoints it has already stood at (the quickstart's maps: it circled in the start room);
      the memory is what tells it where it has been, as in the paper's memory ablation.

    Ties (within 1e-9) are broken by a draw seeded with (seed, step). The reason string names the
    term with the largest lead over the runner-up ("decided by ...").

    ``inputs``: ``full`` (the default, all of the above) or ``vlm``: only what the VLM planner is shown,
    for a like-for-like row beside it: no depth (``open`` is 0 for every option and ``cooc`` counts every
    pixel), no ``unexplored`` (no poses), and ``novelty`` against the ``max_memory`` keyframes the VLM
    planner would be shown (:func:`memory_subset`), not against every keyframe. The semantic maps stay
    (they stand for what the VLM reads off the imagined RGB; still privileged).
    """

    name = "offline"
    TERMS = ("target", "cooccurrence", "open_space", "novelty", "unexplored")

    def __init__(self, seed: int = 0, w_target: float = 10.0, w_cooc: float = 0.5, w_open: float = 1.0,
                 w_novel: float = 0.75, min_target_share: float = 0.001, min_share: float = 0.002,
                 cooc_min_depth: float = 2.5, cooccurrence=None, depth_range: tuple[float, float] = (0.5, 5.0),
                 w_unexplored: float = 1.5, unexplored_radius: float = 2.0, inputs: str = "full",
                 max_memory: int = MAX_MEMORY):
        super().__init__(seed)
        if inputs not in INPUT_SETS:
            raise ValueError(f"inputs: expected full or vlm, got {inputs!r}")
        if isinstance(max_memory, bool) or not isinstance(max_memory, int) or max_memory < 0:
            raise ValueError(f"max_memory: expected an integer >= 0, got {max_memory!r}")
        self.input_set = inputs
        self.max_memory = max_memory
        from imaginenav_eval.agent import cooccurrence as co

        for k, v in (("w_target", w_target), ("w_cooc", w_cooc), ("w_open", w_open), ("w_novel", w_novel),
                     ("min_target_share", min_target_share), ("min_share", min_share),
                     ("cooc_min_depth", cooc_min_depth), ("w_unexplored", w_unexplored),
                     ("unexplored_radius", unexplored_radius)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"{k}: expected a number >= 0, got {v!r}")
        self.w = {"target": float(w_target), "cooccurrence": float(w_cooc), "open_space": float(w_open),
                  "novelty": float(w_novel), "unexplored": float(w_unexplored)}
        if unexplored_radius <= 0:
            raise ValueError(f"unexplored_radius: expected a number > 0, got {unexplored_radius!r}")
        self.unexplored_radius = float(unexplored_radius)
        self.min_target_share = float(min_target_share)
        self.min_share = float(min_share)
        self.cooc_min_depth = float(cooc_min_depth)
        if cooccurrence is None:
            self.prior = co.PRIOR
        elif isinstance(cooccurrence, dict):
            self.prior = co.check_prior(cooccurrence)
        else:
            self.prior = co.load_prior(cooccurrence)
        lo, hi = (float(x) for x in depth_range)
        if not 0 <= lo < hi:
            raise ValueError(f"depth_range: expected 0 <= near < far, got {depth_range!r}")
        self.depth_range = (lo, hi)
        self.privileged = [PRIV_OFFLINE_PLANNER]

    def privileged_for(self, task: str) -> list[str]:
        """On InsINav the semantic terms need the goal instance's category as text (the task gives
        only the goal image): one more privilege there."""
        return self.privileged + ([PRIV_GOAL_CATEGORY] if task == "insinav" else [])

    # -- terms
    def _semantic_terms(self, sem, depth, goal: Goal) -> tuple[float, float, float, list]:
        """(target term, target share, cooc term, [(category, far share, weight), ...])."""
        from imaginenav_eval.sim.objects import CATEGORIES

        if sem is None:
            return 0.0, 0.0, 0.0, []
        s = np.asarray(sem).reshape(-1)
        known = (s >= 0) & (s < len(CATEGORIES))  # holes of a warped view (-1) are unknown, not background
        if not known.any():
            return 0.0, 0.0, 0.0, []
        n_known = int(known.sum())
        share = np.bincount(s[known].astype(np.int64), minlength=len(CATEGORIES)) / n_known
        d = None if depth is None else np.asarray(depth, np.float64).reshape(-1)
        if d is not None and d.shape == s.shape and self.cooc_min_depth > 0:
            far = known & np.isfinite(d) & (d >= self.cooc_min_depth)
            far_share = np.bincount(s[far].astype(np.int64), minlength=len(CATEGORIES)) / n_known
        else:
            far_share = share
        ci_goal = goal.category_index if goal.category_index is not None else -1
        t_share = float(share[ci_goal]) if 0 < ci_goal < len(share) else 0.0
        target = (1.0 + min(1.0, t_share / 0.05)) if t_share >= self.min_target_share and t_share > 0 else 0.0
        keep = 1.0
        seen = []
        for ci in np.nonzero(far_share >= max(self.min_share, 1e-12))[0]:
            name = CATEGORIES[int(ci)]
            if ci == 0 or name == goal.category or goal.category is None:
                continue
            from imaginenav_eval.agent.cooccurrence import weight

            w = weight(goal.category, name, self.prior)
            if w <= 0:
                continue
            p = min(1.0, float(far_share[ci]) / 0.02)
            keep *= 1.0 - w * p
            seen.append((name, float(far_share[ci]), w))
        seen.sort(key=lambda x: -x[1] * x[2])
        return target, t_share, 1.0 - keep, seen

    def _open(self, depth) -> float | None:
        if depth is None:
            return None
        d = np.asarray(depth, np.float64)
        if d.ndim != 2:
            return None
        w = d.shape[1]
        c = d[:, w // 3: w - w // 3]
        ok = np.isfinite(c) & (c > 0)
        if not ok.any():
            return None
        lo, hi = self.depth_range
        return float(np.clip((c[ok] - lo) / (hi - lo), 0.0, 1.0).mean())

    def _novelty(self, options, keyframes, embed) -> np.ndarray | None:
        if embed is None or not keyframes:
            return None
        kf = []
        need = []
        for k in keyframes:
            if k.embedding is not None:
                kf.append(np.asarray(k.embedding, np.float64).reshape(-1))
            elif k.rgb is not None:
                need.append(k.rgb)
        if need:
            kf.extend(np.asarray(embed(np.stack(need)), np.float64).reshape(len(need), -1))
        if not kf:
            return None
        rgbs = [o.rgb for o in options]
        if any(r is None for r in rgbs):
            return None
        e = np.asarray(embed(np.stack(rgbs)), np.float64).reshape(len(options), -1)
        K = np.stack(kf)
        if K.shape[1] != e.shape[1]:
            raise ValueError(f"novelty: keyframe embeddings have {K.shape[1]} dims, embed() gives {e.shape[1]}")
        sim = _unit(e) @ _unit(K).T
        return np.clip(1.0 - sim.max(axis=1), 0.0, 1.0)

    def _unexplored(self, options, keyframes) -> np.ndarray | None:
        poses = [np.asarray(k.pose, np.float64).reshape(-1)[:2] for k in keyframes if k.pose is not None]
        if not poses:
            return None
        P = np.stack(poses)
        W = np.stack([np.asarray(o.pose, np.float64).reshape(-1)[:2] for o in options])
        d = np.sqrt(((W[:, None, :] - P[None, :, :]) ** 2).sum(-1)).min(axis=1)
        return np.clip(d / self.unexplored_radius, 0.0, 1.0)

    def inputs(self) -> list[str]:
        w, vlm = self.w, self.input_set == "vlm"
        out = []
        if w["novelty"] > 0:
            out.append("imagined-rgb")  # embedded for novelty
        out.append("imagined-semantic")
        if not vlm and (w["open_space"] > 0 or (w["cooccurrence"] > 0 and self.cooc_min_depth > 0)):
            out.append("imagined-depth")
        if not vlm and w["unexplored"] > 0:
            out += ["option-waypoints", "keyframe-poses"]
        if w["novelty"] > 0:
            out.append(f"keyframe-rgb(<={self.max_memory})" if vlm else "keyframe-embeddings(all)")
        return out + (["goal-category-text"] if self._goal_text else [])

    def score(self, options, keyframes, goal: Goal, *, embed=None) -> dict:
        """Every option's terms and total (what :meth:`choose` decides on); for reports and tests."""
        like_vlm = self.input_set == "vlm"
        if like_vlm:  # only what the VLM planner is shown: no depth, no poses, its keyframes
            options = [dataclasses.replace(o, depth=None) for o in options]
            keyframes = [dataclasses.replace(k, pose=None) for k in memory_subset(keyframes, self.max_memory)]
        n = len(options)
        T = np.zeros((n, 5))
        unexp = self._unexplored(options, keyframes)
        info = []
        nov = self._novelty(options, keyframes, embed)
        for i, o in enumerate(options):
            target, t_share, cooc, seen = self._semantic_terms(o.semantic, o.depth, goal)
            op = self._open(o.depth)
            T[i] = (target, cooc, 0.5 if op is None else op, 0.0 if nov is None else nov[i],
                    0.0 if unexp is None else unexp[i])
            info.append({"target_share": t_share, "seen": seen, "open_known": op is not None})
        if like_vlm:
            T[:, 2] = 0.0  # the open-space term is off, not "unknown depth" (0.5)
        W = np.array([self.w[t] for t in self.TERMS])
        C = T * W
        return {"terms": T, "contrib": C, "total": C.sum(axis=1), "info": info, "novelty_used": nov is not None,
                "unexplored_used": unexp is not None,
                "semantic_used": any(o.semantic is not None for o in options)}

    def _choose(self, options, keyframes, goal, *, step, embed) -> Decision:
        sc = self.score(options, keyframes, goal, embed=embed)
        total = sc["total"]
        best = np.flatnonzero(total >= total.max() - 1e-9)
        tie = len(best) > 1
        k = int(best[self._rng(step).integers(len(best))]) if tie else int(best[0])
        reason = self._reason(options, goal, sc, k, best)
        self.log.append({"step": int(step), "choice": int(options[k].index),
                         "scores": [round(float(x), 4) for x in total],
                         "terms": {t: [round(float(x), 4) for x in sc["terms"][:, j]] for j, t in enumerate(self.TERMS)},
                         "reason": reason})
        return Decision(choice=int(options[k].index), reason=reason)

    def _reason(self, options, goal, sc, k, best) -> str:
        C, total, info = sc["contrib"], sc["total"], sc["info"]
        label = lambda i: f"view {options[i].index}"  # noqa: E731
        parts = []
        if info[k]["target_share"] > 0 and sc["terms"][k, 0] > 0:
            parts.append(f"{goal.category} visible ({100 * info[k]['target_share']:.1f}% of pixels)")
        if info[k]["seen"]:
            parts.append(f"co-occurrence (objects >= {self.cooc_min_depth:g} m) " + ", ".join(f"{c} {100 * s:.1f}%×{w:.2f}" for c, s, w in info[k]["seen"][:3])
                         + f" = {sc['terms'][k, 1]:.2f}")
        parts.append(f"open space {sc['terms'][k, 2]:.2f}" + ("" if info[k]["open_known"] else " (no depth)"))
        if sc["novelty_used"]:
            parts.append(f"novelty {sc['terms'][k, 3]:.2f}")
        if sc.get("unexplored_used"):
            parts.append(f"unexplored {sc['terms'][k, 4]:.2f}")
        others = [i for i in range(len(options)) if i != k]
        if len(best) > 1:
            decided = "a seeded tie-break between " + ", ".join(label(int(i)) for i in best)
        elif not others:
            decided = "the only option"
        else:
            r = max(others, key=lambda i: total[i])
            lead = C[k] - C[r]
            j = int(np.argmax(lead))
            decided = f"{self.TERMS[j].replace('_', ' ')} (+{lead[j]:.2f} over {label(r)}, total {total[k]:.2f} vs {total[r]:.2f})"
        if not sc["semantic_used"]:
            parts.append("no semantic maps")
        return f"{label(k)}: " + "; ".join(parts) + f"; decided by {decided}"


# ---------------------------------------------------------------------------- VLM

# USD per million tokens (prompt, completion), as OpenAI lists them; override with the price options
PRICES_PER_MTOK = {
    "gpt-4o-mini": (0.15, 0.60),
    "gpt-4o": (2.50, 10.00),
    "gpt-4-turbo": (10.00, 30.00),
    "gpt-4.1-nano": (0.10, 0.40),
    "gpt-4.1-mini": (0.40, 1.60),
    "gpt-4.1": (2.00, 8.00),
}


def _price_for(model: str):
    m = model.lower()
    for name in sorted(PRICES_PER_MTOK, key=len, reverse=True):  # longest prefix first
        if m == name or m.startswith(name + "-"):
            return PRICES_PER_MTOK[name]
    return None


class PromptTemplate:
    """An editable prompt file: ``[system]`` and ``[user]`` sections, ``$placeholders``, ``#`` comments."""

    FIELDS = ("target", "goal_image", "n", "labels", "options", "memory", "step")

    def __init__(self, text: str, where: str = "prompt"):
        sections: dict[str, list[str]] = {}
        cur = None
        for line in text.splitlines():
            if line.lstrip().startswith("#"):
                continue
            s = line.strip()
            if s in ("[system]", "[user]"):
                cur = s[1:-1]
                sections.setdefault(cur, [])
                continue
            if cur is None:
                if s:
                    raise ValueError(f"{where}: text before the first [system] or [user] line")
                continue
            sections[cur].append(line)
        if "user" not in sections:
            raise ValueError(f"{where}: no [user] section")
        self.where = where
        self.system = string.Template("\n".join(sections.get("system", [])).strip())
        self.user = string.Template("\n".join(sections["user"]).strip())
        dummy = {f: "x" for f in self.FIELDS}
        for t in (self.system, self.user):
            try:
                t.substitute(dummy)
            except KeyError as exc:
                raise ValueError(f"{where}: unknown placeholder ${exc.args[0]} "
                                 f"(known: {', '.join('$' + f for f in self.FIELDS)})") from None
            except ValueError as exc:
                raise ValueError(f"{where}: {exc} (write $$ for a literal dollar sign)") from None

    @classmethod
    def load(cls, path_or_task: str) -> "PromptTemplate":
        """A template file, or the packaged one for a task name (``objectnav`` / ``insinav``)."""
        if path_or_task in ("objectnav", "insinav"):
            text = resources.files("imaginenav_eval.agent").joinpath("prompts", f"{path_or_task}.txt").read_text("utf-8")
            return cls(text, f"prompts/{path_or_task}.txt")
        p = Path(path_or_task)
        try:
            text = p.read_text("utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            why = exc.strerror if isinstance(exc, OSError) and exc.strerror else type(exc).__name__
            raise ValueError(f"{p}: cannot read the prompt template ({why})") from None
        return cls(text, str(p))

    def render(self, **fields) -> tuple[str, str]:
        vals = {k: str(v) for k, v in fields.items()}
        return self.system.substitute(vals), self.user.substitute(vals)


def _label_tile(rgb, size: int, label: str, band: int | None = None) -> np.ndarray:
    """``rgb`` resized to ``size``×``size`` with a dark label band on top (white text)."""
    import cv2

    band = band or max(16, size // 8)
    if rgb is None:
        img = np.full((size, size, 3), 40, np.uint8)
        cv2.putText(img, "no view", (size // 8, size // 2), cv2.FONT_HERSHEY_SIMPLEX, size / 300, (200, 200, 200), 1,
                    cv2.LINE_AA)
    else:
        a = np.asarray(rgb)
        if a.dtype != np.uint8:
            a = np.clip(a, 0, 255).astype(np.uint8)
        if a.ndim == 2:
            a = np.repeat(a[..., None], 3, axis=2)
        img = cv2.resize(np.ascontiguousarray(a[..., :3]), (size, size), interpolation=cv2.INTER_LINEAR)
    head = np.full((band, size, 3), 25, np.uint8)
    scale = band / 32.0
    cv2.putText(head, label, (4, int(band * 0.75)), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255),
                max(1, int(round(scale * 2))), cv2.LINE_AA)
    return np.concatenate([head, img], axis=0)


def _row(tiles: list[np.ndarray], gap: int = 4) -> np.ndarray:
    h = max(t.shape[0] for t in tiles)
    out = []
    for i, t in enumerate(tiles):
        if t.shape[0] < h:
            t = np.concatenate([t, np.full((h - t.shape[0], t.shape[1], 3), 255, np.uint8)], axis=0)
        out.append(t)
        if i < len(tiles) - 1:
            out.append(np.full((h, gap, 3), 255, np.uint8))
    return np.concatenate(out, axis=1)


def _stack(rows: list[np.ndarray], gap: int = 6) -> np.ndarray:
    w = max(r.shape[1] for r in rows)
    out = []
    for i, r in enumerate(rows):
        if r.shape[1] < w:
            r = np.concatenate([r, np.full((r.shape[0], w - r.shape[1], 3), 255, np.uint8)], axis=1)
        out.append(r)
        if i < len(rows) - 1:
            out.append(np.full((gap, w, 3), 255, np.uint8))
    return np.concatenate(out, axis=0)


def _title(text: str, width: int, height: int = 22) -> np.ndarray:
    import cv2

    img = np.full((height, width, 3), 255, np.uint8)
    cv2.putText(img, text, (4, int(height * 0.72)), cv2.FONT_HERSHEY_SIMPLEX, height / 36.0, (0, 0, 0), 1, cv2.LINE_AA)
    return img


class VLMPlanner(Planner):
    """The paper's VLM planner over an OpenAI-compatible chat-completions server.

    Options (all keyword): ``base_url``, ``model``, ``server`` (auto|openai|vllm|ollama|sglang),
    ``api_key_env`` (name of the environment variable holding the key; ``auto``: ``OPENAI_API_KEY`` for
    https://api.openai.com only, no key for other servers; None: never a key), ``images``
    (stitched|separate), ``single_image`` (auto|True|False: put options, goal image and memory into
    ONE image; auto = True for vllm and ollama with stitched images, and for any server from its first
    refusal of several images on: the refused request is re-sent as one image, ``stats()`` records
    it), ``json_mode`` (auto|schema|none), ``timeout_s``, ``retries``, ``backoff_s``, ``max_backoff_s``,
    ``max_retry_after_s``, ``max_calls`` (HTTP requests for the whole run, retries and re-asks
    included; then every call falls back), ``reask`` (re-asks after an unusable answer),
    ``fallback`` (random|offline), ``prompt`` (template file; default the packaged one for the
    task), ``tile`` / ``memory_tile`` (pixels per option / keyframe tile), ``max_memory`` (keyframes
    sent, evenly spaced when there are more), ``image_format`` (jpeg|png), ``jpeg_quality``,
    ``detail``, ``temperature``, ``max_tokens``, ``price_prompt_per_mtok`` /
    ``price_completion_per_mtok`` (USD; default from :data:`PRICES_PER_MTOK` by model name, else
    0), ``extra_body`` (merged into every request body), ``dump_dir`` (write the images sent), ``seed``.
    """

    name = "vlm"

    def __init__(self, base_url: str = "https://api.openai.com/v1", model: str = "gpt-4o-mini", *,
                 server: str = "auto", api_key_env: str | None = "auto", images: str = "stitched",
                 single_image="auto", json_mode: str = "auto", timeout_s: float = 60.0, retries: int = 4,
                 backoff_s: float = 1.0, max_backoff_s: float = 30.0, max_retry_after_s: float = 120.0,
                 max_calls: int | None = None, reask: int = 1, fallback: str = "random", prompt: str | None = None,
                 tile: int = 256, memory_tile: int = 160, max_memory: int = MAX_MEMORY, image_format: str = "jpeg",
                 jpeg_quality: int = 90, detail: str | None = None, temperature: float | None = 0.0,
                 max_tokens: int | None = 400, price_prompt_per_mtok: float | None = None,
                 price_completion_per_mtok: float | None = None, extra_body: dict | None = None,
                 dump_dir: str | None = None, seed: int = 0, rate_limit: float | None = None, rate_limiter=None,
                 prompt_file: str | None = None, budget="shared", sleep=time.sleep):
        super().__init__(seed)
        from imaginenav_eval.agent.vlm import ChatClient

        self.client = ChatClient(base_url, model, server=server, api_key_env=api_key_env, json_mode=json_mode,
                                 timeout_s=timeout_s, retries=retries, backoff_s=backoff_s,
                                 max_backoff_s=max_backoff_s, max_retry_after_s=max_retry_after_s,
                                 max_requests=max_calls, temperature=temperature, max_tokens=max_tokens,
                                 detail=detail, extra_body=extra_body, seed=seed, rate_limit=rate_limit,
                                 rate_limiter=rate_limiter, budget=budget, sleep=sleep)
        if prompt is not None and prompt_file is not None and str(prompt) != str(prompt_file):
            raise ValueError("prompt and prompt_file: give one of them (they are the same option)")
        prompt = prompt if prompt is not None else prompt_file
        if images not in ("stitched", "separate"):
            raise ValueError(f"images: expected stitched or separate, got {images!r}")
        if single_image == "auto":
            single = images == "stitched" and self.client.server in ("vllm", "ollama")
        elif isinstance(single_image, bool):
            single = single_image
        else:
            raise ValueError(f"single_image: expected auto, true or false, got {single_image!r}")
        if single and images == "separate":
            raise ValueError("single_image: separate images need a server that takes several images per prompt; "
                             "use images=stitched for one-image servers")
        if fallback not in ("random", "offline"):
            raise ValueError(f"fallback: expected random or offline, got {fallback!r}")
        if image_format not in ("jpeg", "png"):
            raise ValueError(f"image_format: expected jpeg or png, got {image_format!r}")
        for k, v, lo in (("reask", reask, 0), ("tile", tile, 32), ("memory_tile", memory_tile, 32),
                         ("max_memory", max_memory, 0), ("jpeg_quality", jpeg_quality, 1)):
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"{k}: expected an integer >= {lo}, got {v!r}")
        key_env = self.client.api_key_env
        if self.client.host_is_openai and key_env and not _env_has(key_env):
            raise ValueError(f"api_key_env: ${key_env} is not set (the OpenAI API needs a key)")
        self.images = images
        self.single_image = single
        self._single_opt = single_image
        self.single_image_adapted: str | None = None  # why auto switched to one image (the server's refusal)
        self._goal_image = False  # this episode's goal came with an image (InsINav)
        self.reask = reask
        self.fallback = fallback
        self.tile, self.memory_tile, self.max_memory = tile, memory_tile, max_memory
        self.image_format, self.jpeg_quality = image_format, jpeg_quality
        self.dump_dir = Path(dump_dir) if dump_dir else None
        self._prompt_opt = prompt
        self._templates: dict[str, PromptTemplate] = {}
        if prompt is not None:
            self._templates["*"] = PromptTemplate.load(prompt)
        table = _price_for(model)
        pp = price_prompt_per_mtok if price_prompt_per_mtok is not None else (table[0] if table else 0.0)
        pc = price_completion_per_mtok if price_completion_per_mtok is not None else (table[1] if table else 0.0)
        for k, v in (("price_prompt_per_mtok", pp), ("price_completion_per_mtok", pc)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"{k}: expected a price >= 0, got {v!r}")
        self.prices = (float(pp), float(pc))
        self.price_source = ("option" if price_prompt_per_mtok is not None or price_completion_per_mtok is not None
                             else "table" if table else "none (local model: 0)")
        self._offline = OfflinePlanner(seed=seed) if fallback == "offline" else None
        self.privileged = [PRIV_OFFLINE_PLANNER] if fallback == "offline" else []
        self._v = {"vlm_decisions": 0, "requests": 0, "retries": 0, "reasks": 0, "repaired": 0,
                   "budget_exhausted": 0, "usage_missing": 0, "http_errors": 0, "wait_s": 0.0, "rate_wait_s": 0.0,
                   "encode_s": 0.0, "single_image_adaptations": 0}

    def privileged_for(self, task: str) -> list[str]:
        """The offline fallback (when chosen) reads the InsINav goal's category text too."""
        return self._offline.privileged_for(task) if self._offline is not None else []

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        self._goal_image = False
        if seed is not None:
            self.client.seed = self.seed  # local servers sample with the episode's seed
            if self._offline is not None:
                self._offline.reset(seed)

    # -- prompt and images
    def template(self, task: str) -> PromptTemplate:
        key = "*" if "*" in self._templates else task
        if key not in self._templates:
            self._templates[key] = PromptTemplate.load("insinav" if task == "insinav" else "objectnav")
        return self._templates[key]

    def _encode(self, img: np.ndarray):
        import cv2

        from imaginenav_eval.agent.vlm import Image

        bgr = np.ascontiguousarray(img[..., ::-1])
        if self.image_format == "png":
            ok, buf = cv2.imencode(".png", bgr)
            mime = "image/png"
        else:
            ok, buf = cv2.imencode(".jpg", bgr, [int(cv2.IMWRITE_JPEG_QUALITY), self.jpeg_quality])
            mime = "image/jpeg"
        if not ok:
            raise RuntimeError("could not encode an image")
        return Image(buf.tobytes(), mime)

    def _memory_subset(self, keyframes: list[Keyframe]) -> list[Keyframe]:
        return memory_subset(keyframes, self.max_memory)

    def inputs(self) -> list[str]:
        out = ["imagined-rgb", "option-directions"]
        if self.max_memory > 0:
            out.append(f"keyframe-rgb(<={self.max_memory})")
        if self._goal_image:
            out.append("goal-image")
        if self._goal_text:  # ObjectNav's goal; on InsINav only when a component declared it
            out.append("goal-category-text")
        if self._offline is not None:  # what the recorded fallback reads when it chooses
            out += [f"fallback:{x}" for x in self._offline.inputs()]
        return out

    def preflight(self) -> dict:
        """The client's :meth:`~imaginenav_eval.agent.vlm.ChatClient.check`: raises ``VLMConfigError``
        when the server refuses the key, the model or the path."""
        return self.client.check()

    def _adapt_single_image(self, why: str) -> bool:
        """``single_image="auto"`` and stitched images: from now on one image per request (True)."""
        if self._single_opt != "auto" or self.images != "stitched" or self.single_image:
            return False
        self.single_image = True
        self.single_image_adapted = why[:300]
        self._v["single_image_adaptations"] += 1
        return True

    def build_request(self, options: list[Option], keyframes: list[Keyframe], goal: Goal, *, step: int):
        """(messages, schema, images as arrays) for one planning call; the same inputs give the same bytes."""
        from imaginenav_eval.agent.vlm import choice_schema

        n = len(options)
        mem = self._memory_subset(keyframes)
        tier = lambda k: (k.tier or "?")[:1].upper()  # noqa: E731
        target = goal.target_words()
        has_goal_img = goal.task == "insinav" and goal.image is not None
        labels = [f"Option {i + 1}" for i in range(n)]
        dirs = "; ".join(f"Option {i + 1} looks {_direction_words(o.index)}" for i, o in enumerate(options))
        if any(o.hole_fraction > 0 for o in options):
            dirs += (". Flat magenta areas in an imagined view are parts you have not seen yet: unknown, "
                     "not objects")
        opt_tiles = [_label_tile(o.rgb, self.tile, labels[i]) for i, o in enumerate(options)]
        mem_tiles = [_label_tile(k.rgb, self.memory_tile, f"step {k.step} {tier(k)}") for k in mem]
        goal_tile = _label_tile(goal.image, self.tile, "GOAL") if has_goal_img else None
        arrays: list[np.ndarray] = []
        parts_after: list = []  # (text or array) in message order after the prompt
        goal_txt = ""
        if self.images == "separate":
            if has_goal_img:
                parts_after += ["Goal image:", goal_tile]
                goal_txt = "The goal image comes first, before the options."
            for i in range(n):
                parts_after += [f"{labels[i]}:", opt_tiles[i]]
            for k, t in zip(mem, mem_tiles):
                parts_after += [f"Memory keyframe, step {k.step} ({k.tier}):", t]
            first = 2 if has_goal_img else 1
            opts_txt = (f"Images {first} to {first + n - 1} are the imagined views of Option 1 to Option {n}, "
                        f"one image per option, each after its label. Each is what you would see after walking "
                        f"to that option's waypoint. {dirs}.")
            mem_txt = (f"The last {len(mem)} images are memory keyframes of places you have already been, oldest "
                       f"first, each labelled with the step it was seen at and its memory tier (recent, medium, "
                       f"distant)." if mem else "You have no memory keyframes yet.")
        else:
            strip = _row(opt_tiles)
            mem_rows = [_row(mem_tiles[i:i + 6]) for i in range(0, len(mem_tiles), 6)]
            if self.single_image:
                rows = [_title(f"OPTIONS 1-{n}", strip.shape[1]), strip]
                if has_goal_img:
                    rows += [_title("GOAL IMAGE", strip.shape[1]), goal_tile]
                if mem_rows:
                    rows += [_title("MEMORY (oldest first)", strip.shape[1])] + mem_rows
                arrays_one = _stack(rows)
                parts_after.append(arrays_one)
                opts_txt = (f"The image shows, at the top, {n} imagined views stitched side by side and labelled "
                            f"Option 1 to Option {n} from left to right. Each is what you would see after walking to "
                            f"that option's waypoint. {dirs}.")
                goal_txt = "It is the tile labelled GOAL in the image, below the options." if has_goal_img else ""
                mem_txt = ("Below them, under MEMORY, are keyframes of places you have already been, oldest first, "
                           "each labelled with the step it was seen at and its memory tier (R recent, M medium, "
                           "D distant)." if mem else "You have no memory keyframes yet.")
            else:
                parts_after.append(strip)
                opts_txt = (f"Image 1 shows {n} imagined views stitched side by side and labelled Option 1 to "
                            f"Option {n} from left to right. Each is what you would see after walking to that "
                            f"option's waypoint. {dirs}.")
                nxt = 2
                if has_goal_img:
                    parts_after.append(goal_tile)
                    goal_txt = f"The goal image is image {nxt}."
                    nxt += 1
                if mem_rows:
                    parts_after.append(_stack(mem_rows))
                    mem_txt = (f"Image {nxt} shows memory keyframes of places you have already been, oldest first, "
                               f"each labelled with the step it was seen at and its memory tier (R recent, M medium, "
                               f"D distant).")
                else:
                    mem_txt = "You have no memory keyframes yet."
        tpl = self.template(goal.task)
        system, user = tpl.render(target=target, goal_image=goal_txt, n=n,
                                  labels=", ".join(str(i + 1) for i in range(n)), options=opts_txt, memory=mem_txt,
                                  step=step)
        t0 = time.perf_counter()
        parts: list = [user]
        for p in parts_after:
            if isinstance(p, np.ndarray):
                arrays.append(p)
                parts.append(self._encode(p))
            else:
                parts.append(p)
        self._v["encode_s"] += time.perf_counter() - t0
        messages = ([{"role": "system", "parts": [system]}] if system else []) + [{"role": "user", "parts": parts}]
        return messages, choice_schema(n), arrays

    # -- the decision
    def _fallback(self, options, keyframes, goal, step, embed, why: str) -> tuple[int, str]:
        if self._offline is not None:
            d = self._offline.choose(options, keyframes, goal, step=step, embed=embed)
            k = next(i for i, o in enumerate(options) if o.index == d.choice)
            return k, f"fallback (offline planner, privileged semantics) after: {why}; {d.reason}"
        k = int(self._rng(step).integers(len(options)))
        return k, f"fallback (seeded random choice) after: {why}"

    def _choose(self, options, keyframes, goal, *, step, embed) -> Decision:
        from imaginenav_eval.agent.vlm import (VLMBudgetExceeded, VLMConfigError, VLMError, VLMTooManyImages,
                                               parse_answer)

        self._goal_image = self._goal_image or (goal.task == "insinav" and goal.image is not None)
        messages, schema, arrays = self.build_request(options, keyframes, goal, step=step)
        if self.dump_dir is not None:
            self._dump(arrays, step)
        n = len(options)
        rec = {"step": int(step), "images": len(arrays), "requests": 0, "retries": 0, "reasks": 0,
               "prompt_tokens": 0, "completion_tokens": 0, "latency_s": 0.0, "repairs": [], "errors": []}
        parsed = None
        text = None
        why = None
        budget = False
        attempt = 0
        while attempt <= self.reask:
            try:
                res = self.client.chat(messages, schema)
            except VLMTooManyImages as exc:
                if attempt > 0 or not self._adapt_single_image(str(exc)):
                    raise
                # the server takes one image per request: the same request as one stitched image
                if getattr(exc, "result", None) is not None:
                    self._add_result(rec, exc.result)
                messages, schema, arrays = self.build_request(options, keyframes, goal, step=step)
                if self.dump_dir is not None:
                    self._dump(arrays, step)
                rec["images"] = len(arrays)
                rec["single_image_adapted"] = True
                continue
            except VLMConfigError:
                raise
            except VLMBudgetExceeded as exc:
                if getattr(exc, "result", None) is not None:
                    self._add_result(rec, exc.result)
                why, budget = str(exc), True
                break
            except VLMError as exc:
                if getattr(exc, "result", None) is not None:
                    self._add_result(rec, exc.result)
                self._v["http_errors"] += 1
                why = str(exc)
                rec["errors"].append(why)
                break
            self._add_result(rec, res)
            text = res.text
            parsed = parse_answer(text, n)
            rec["repairs"] += parsed.repairs
            if parsed.choice is not None:
                break
            why = f"unusable answer: {parsed.error}"
            rec["errors"].append(why)
            attempt += 1
            if attempt <= self.reask:
                rec["reasks"] += 1
                self._v["reasks"] += 1
                messages = messages + [
                    {"role": "assistant", "parts": [text]},
                    {"role": "user", "parts": [f"Your answer could not be used ({parsed.error}). Reply with only the "
                                               f"JSON object {{\"Reason\": \"<one sentence>\", \"Choice\": <an integer "
                                               f"among {', '.join(str(i + 1) for i in range(n))}>}}."]},
                ]
        ok = parsed is not None and parsed.choice is not None
        if ok:
            k = parsed.choice - 1
            reason = parsed.reason
            self._v["vlm_decisions"] += 1
            if parsed.repairs:
                self._v["repaired"] += 1
        else:
            self._n["failures"] += 0 if budget else 1
            self._v["budget_exhausted"] += int(budget)
            if budget:
                why = f"max_calls budget spent ({self.client.max_requests} requests)"
            k, reason = self._fallback(options, keyframes, goal, step, embed, why or "no answer")
        rec.update(choice=int(options[k].index), label=k + 1, reason=reason, fallback=not ok,
                   fallback_kind=None if ok else self.fallback, budget_exhausted=budget,
                   raw=None if text is None else text[:2000])
        self.log.append(rec)
        return Decision(choice=int(options[k].index), reason=reason, latency_s=rec["latency_s"],
                        prompt_tokens=rec["prompt_tokens"], completion_tokens=rec["completion_tokens"],
                        fallback=not ok, raw=None if text is None else text[:4000])

    def _add_result(self, rec: dict, res) -> None:
        rec["requests"] += res.requests
        rec["retries"] += res.retries
        rec["prompt_tokens"] += res.prompt_tokens
        rec["completion_tokens"] += res.completion_tokens
        rec["latency_s"] += res.latency_s
        rec["errors"] += res.errors
        if res.text and not res.usage_reported:
            self._v["usage_missing"] += 1
        self._v["requests"] += res.requests
        self._v["retries"] += res.retries
        self._v["wait_s"] += float(sum(res.waits_s))
        self._v["rate_wait_s"] += res.rate_wait_s

    def _dump(self, arrays, step: int) -> None:
        import cv2

        self.dump_dir.mkdir(parents=True, exist_ok=True)
        for i, a in enumerate(arrays):
            cv2.imwrite(str(self.dump_dir / f"call{self._n['calls']:05d}_step{step:04d}_{i}.png"),
                        np.ascontiguousarray(a[..., ::-1]))

    def _counters(self) -> dict:
        return {**super()._counters(), **self._v, "requests": self.client.requests_sent}

    def _cost(self, c: dict) -> float:
        pp, pc = self.prices
        return (c["prompt_tokens"] * pp + c["completion_tokens"] * pc) / 1e6

    def stats(self) -> dict:
        s = super().stats()
        pp, pc = self.prices
        b = self.client.budget
        s["budget"] = {"max_calls": getattr(b, "limit", None), "used": getattr(b, "used", None)}
        s["price_per_mtok"] = {"prompt": pp, "completion": pc, "source": self.price_source}
        s["json_downgraded"] = self.client.json_downgraded
        s["images"] = self.images
        s["single_image"] = self.single_image
        s["single_image_option"] = self._single_opt
        s["single_image_adapted"] = self.single_image_adapted
        s["api_key_env"] = self.client.api_key_env if self.client.key_sent else None  # the NAME, never the key
        s["fallback_kind"] = self.fallback
        s["client"] = self.client.describe()
        s["prompt"] = self._prompt_opt or "packaged"
        return s


def _env_has(name: str) -> bool:
    import os

    return bool(os.environ.get(name))
