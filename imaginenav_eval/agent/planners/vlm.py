"""``vlm``: the paper's planner on any OpenAI-compatible chat-completions server (through
:mod:`imaginenav_eval.agent.vlm`), with the prompt as an editable template file."""

from __future__ import annotations

import math
import string
import time
from importlib import resources
from pathlib import Path

import numpy as np

from imaginenav_eval.agent.planners.base import MAX_MEMORY, Planner, _direction_words, memory_subset
from imaginenav_eval.agent.planners.offline import OfflinePlanner
from imaginenav_eval.agent.types import PRIV_OFFLINE_PLANNER, Decision, Goal, Keyframe, Option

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
            prompt = resources.files("imaginenav_eval.agent").joinpath("prompts", f"{path_or_task}.txt")
            text = prompt.read_text("utf-8")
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
        if self._goal_from_image:  # InsINav: the category the agent's segmenter read from the goal image
            from imaginenav_eval.agent.planners.base import GOAL_CATEGORY_FROM_IMAGE

            out.append(GOAL_CATEGORY_FROM_IMAGE)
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
        from imaginenav_eval.agent.vlm import (
            VLMBudgetExceeded,
            VLMConfigError,
            VLMError,
            VLMTooManyImages,
            parse_answer,
        )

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
