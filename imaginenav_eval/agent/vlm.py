"""A small chat-completions client for vision-language models, on the standard library only.

It speaks the OpenAI chat-completions protocol that OpenAI, vLLM, SGLang and Ollama (``/v1``) all
serve, plus Ollama's native ``/api/chat`` when the base URL does not end in ``/v1``. Written on
``urllib`` rather than the ``openai`` SDK because the planner needs exactly one endpoint and full
control of what the SDK hides: the raw request body (each server enforces JSON its own way), the
retry policy (backoff on 429/5xx honouring ``Retry-After``, a request budget counted per HTTP
request), the raw answer text for the repair pass, and no extra dependency or import cost.

Request shapes by ``server`` (see :func:`json_constraint`):

* ``openai``: ``response_format = {"type": "json_schema", "json_schema": {"name", "schema", "strict": true}}``
* ``vllm`` (>= 0.12): ``structured_outputs = {"json": schema}`` at the top level of the body (what
  the OpenAI SDK's ``extra_body`` sends)
* ``sglang``: ``response_format = {"type": "json_schema", "json_schema": {"name", "schema"}}``
* ``ollama``: native ``/api/chat`` with ``format = schema`` (Ollama >= 0.5) and base64 ``images`` per
  message; with a ``.../v1`` base URL the OpenAI shape with ``response_format`` (Ollama >= 0.5
  honours it through its grammar sampler).

``server="auto"`` picks by the base URL: host ``api.openai.com`` → openai, port 11434 → ollama,
port 30000 → sglang, port 8000 → vllm, anything else → openai (the most widely accepted shape).

Images travel as base64 data URLs (``data:image/jpeg;base64,...``); older Ollama versions refuse
remote image URLs.

The API key is read from the environment variable named by ``api_key_env`` at each request and never
stored, logged or written anywhere (only the variable's NAME is recorded). ``api_key_env="auto"`` (the
default) sends ``$OPENAI_API_KEY`` to OpenAI's own API only (``https``, host ``api.openai.com``) and no key
to any other server: a lab server needs its variable named. A redirect to another origin (scheme, host
or port) never carries the ``Authorization`` header.

:meth:`ChatClient.check` asks the server once before a run (``GET {base}/models``, else a one-token chat
request) so that a wrong key, model or path (401, 403, 404) fails the run before it starts.
"""

from __future__ import annotations

import ast
import base64
import dataclasses
import email.utils
import functools
import http.client
import json
import math
import os
import re
import socket
import threading
import time
import urllib.error
import urllib.parse
import urllib.request

from imaginenav_data.errors import UserError

SERVERS = ("openai", "vllm", "ollama", "sglang")
# a 400 that names one of these refuses the JSON constraint (json_mode auto then asks without it)
_CONSTRAINT_WORDS = ("response_format", "structured_output", "json_schema", "format", "schema", "guided", "grammar")
_TOO_MANY_IMAGES = re.compile(r"at most \d+ image|limit[-_]mm[-_]per[-_]prompt|only (?:supports? )?one image|"
                              r"too many images|more than \d+ images?")
JSON_MODES = ("auto", "schema", "none")
OPENAI_KEY_ENV = "OPENAI_API_KEY"
_ENV_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_LOOPBACK = {"localhost", "127.0.0.1", "::1", "[::1]"}


@functools.lru_cache(maxsize=1)
def _ssl_context():
    """The process's one default SSL context (thread-safe to share; verifying as urllib's default does): building
    a client (one per planner: a sweep builds hundreds) then does not reload the CA store (~80 ms) each time."""
    import ssl

    return ssl.create_default_context()


class VLMError(RuntimeError):
    """A chat call that produced no usable response (after the retries)."""

    def __init__(self, message: str, *, status: int | None = None, retryable: bool = False):
        super().__init__(message)
        self.status = status
        self.retryable = retryable


class VLMBudgetExceeded(VLMError):
    """The request budget (``max_requests``) is spent; no request was sent."""


class VLMConfigError(VLMError, UserError):
    """The server refuses us for a reason no retry fixes (401, 403, 404, too many images): a
    misconfigured run. A ``UserError`` too, so the CLI prints it as one line and exits 2. ``fatal``:
    the runner stops the run at the first episode that raises it (every other episode would too)."""

    fatal = True


class VLMTooManyImages(VLMConfigError):
    """A 400 saying the server takes fewer images per request (vLLM's "At most 1 image(s) may be
    provided in one request"); the planner with ``single_image="auto"`` re-sends one stitched image."""


def default_api_key_env(base_url: str) -> str | None:
    """``api_key_env="auto"``: ``OPENAI_API_KEY`` for OpenAI's own API (https, host api.openai.com, port
    443), else None (no key is sent to other servers unless their variable is named)."""
    u = urllib.parse.urlsplit(base_url)
    try:
        port = u.port
    except ValueError:
        return None
    if u.scheme.lower() == "https" and (u.hostname or "").lower() == "api.openai.com" and port in (None, 443):
        return OPENAI_KEY_ENV
    return None


def _origin(url: str) -> tuple:
    u = urllib.parse.urlsplit(url)
    scheme = u.scheme.lower()
    try:
        port = u.port
    except ValueError:
        port = None
    return scheme, (u.hostname or "").lower(), port or {"http": 80, "https": 443}.get(scheme)


class _NoAuthAcrossOrigins(urllib.request.HTTPRedirectHandler):
    """urllib's redirect handler copies every header to the new URL; this one drops ``Authorization``
    when the redirect leaves the origin (scheme, host or port), so a key never reaches another host."""

    def redirect_request(self, req, fp, code, msg, headers, newurl):
        new = super().redirect_request(req, fp, code, msg, headers, newurl)
        if new is not None and _origin(req.full_url) != _origin(new.full_url):
            for d in (new.headers, new.unredirected_hdrs):
                for k in [k for k in d if k.lower() == "authorization"]:
                    del d[k]
        return new


def _config_hint(status: int, key_env: str | None) -> str:
    if status == 401:
        if key_env and os.environ.get(key_env):
            return f"check the API key in ${key_env}"
        return (f"${key_env} is not set" if key_env else
                "no API key was sent: name the environment variable holding it with --vlm-api-key-env")
    return {403: "the key may lack access", 404: "check the base URL and model name"}[status]


def choice_schema(n_options: int) -> dict:
    """JSON schema of the planner's answer ``{"Reason": str, "Choice": 1..n}`` (Reason first, so a
    constrained decoder writes the reasoning before the choice)."""
    return {
        "type": "object",
        "properties": {
            "Reason": {"type": "string"},
            "Choice": {"type": "integer", "enum": list(range(1, n_options + 1))},
        },
        "required": ["Reason", "Choice"],
        "additionalProperties": False,
    }


def detect_server(base_url: str) -> str:
    """The ``server="auto"`` rule (module docstring)."""
    u = urllib.parse.urlsplit(base_url)
    host = (u.hostname or "").lower()
    if host.endswith("api.openai.com"):
        return "openai"
    port = u.port
    return {11434: "ollama", 30000: "sglang", 8000: "vllm"}.get(port, "openai")


def json_constraint(server: str, schema: dict, *, native_ollama: bool = False) -> dict:
    """The body fields that make ``server`` enforce ``schema`` (merged into the request body)."""
    if server == "vllm":
        return {"structured_outputs": {"json": schema}}
    if server == "ollama" and native_ollama:
        return {"format": schema}
    if server == "sglang":
        return {"response_format": {"type": "json_schema", "json_schema": {"name": "planner_choice", "schema": schema}}}
    return {"response_format": {"type": "json_schema",
                                "json_schema": {"name": "planner_choice", "schema": schema, "strict": True}}}


class RateLimiter:
    """At most ``rate`` requests per second across the threads of a process (token spacing)."""

    def __init__(self, rate: float):
        if not (isinstance(rate, (int, float)) and math.isfinite(rate) and rate > 0):
            raise ValueError(f"rate_limit: expected a positive number of requests per second, got {rate!r}")
        self.interval = 1.0 / float(rate)
        self._next = 0.0
        self._lock = threading.Lock()

    def acquire(self) -> float:
        """Block until the next slot; the seconds waited."""
        with self._lock:
            now = time.monotonic()
            slot = max(now, self._next)
            self._next = slot + self.interval
        wait = slot - now
        if wait > 0:
            time.sleep(wait)
        return wait


_SHARED_LIMITERS: dict[float, RateLimiter] = {}
_SHARED_LOCK = threading.Lock()


def shared_rate_limiter(rate: float) -> RateLimiter:
    """The process-wide limiter for ``rate`` (every client of one process with that rate shares it)."""
    with _SHARED_LOCK:
        if rate not in _SHARED_LIMITERS:
            _SHARED_LIMITERS[rate] = RateLimiter(rate)
        return _SHARED_LIMITERS[rate]


class RequestBudget:
    """A thread-safe count of HTTP requests against a limit (``None``: unlimited)."""

    def __init__(self, limit: int | None):
        self.limit = limit
        self.used = 0
        self._lock = threading.Lock()

    def take(self) -> bool:
        """Count one request; False (and nothing counted) once the limit is reached."""
        with self._lock:
            if self.limit is not None and self.used >= self.limit:
                return False
            self.used += 1
            return True


_BUDGETS: dict[tuple, RequestBudget] = {}


def shared_request_budget(base_url: str, model: str, limit: int | None) -> RequestBudget:
    """The process-wide budget of every client with this base URL, model and limit, so the K threads of
    a concurrent run share one cap (worker processes each have their own: divide the cap by them)."""
    key = (base_url.rstrip("/"), model, limit)
    with _SHARED_LOCK:
        if key not in _BUDGETS:
            _BUDGETS[key] = RequestBudget(limit)
        return _BUDGETS[key]


def reset_request_budgets() -> None:
    """Forget the shared budgets (a long-lived process starting a new run)."""
    with _SHARED_LOCK:
        _BUDGETS.clear()


def data_url(image_bytes: bytes, mime: str) -> str:
    return f"data:{mime};base64,{base64.b64encode(image_bytes).decode('ascii')}"


@dataclasses.dataclass
class Image:
    """An encoded image in a message (PNG or JPEG bytes)."""

    data: bytes
    mime: str = "image/jpeg"


@dataclasses.dataclass
class ChatResult:
    text: str
    prompt_tokens: int = 0
    completion_tokens: int = 0
    usage_reported: bool = False
    latency_s: float = 0.0  # wall time of this chat() call, waits and retries included
    requests: int = 0  # HTTP requests sent for it
    retries: int = 0
    waits_s: list = dataclasses.field(default_factory=list)
    json_downgraded: bool = False
    rate_wait_s: float = 0.0  # time spent waiting for the rate limiter
    errors: list = dataclasses.field(default_factory=list)  # one line per failed attempt


def parse_retry_after(value: str | None, now: float | None = None) -> float | None:
    """Seconds to wait from a ``Retry-After`` header (delta-seconds or an HTTP date); None if absent/bad."""
    if value is None:
        return None
    v = value.strip()
    try:
        s = float(v)
        return max(0.0, s) if math.isfinite(s) else None
    except ValueError:
        pass
    try:
        dt = email.utils.parsedate_to_datetime(v)
    except (TypeError, ValueError, IndexError):
        return None
    if dt is None:
        return None
    return max(0.0, dt.timestamp() - (time.time() if now is None else now))


class ChatClient:
    """One chat-completions endpoint with retries, a request budget and JSON enforcement.

    ``messages`` given to :meth:`chat` are a neutral list of ``{"role": str, "parts": [str | Image]}``;
    the client writes them in the server's shape.
    """

    def __init__(self, base_url: str, model: str, *, server: str = "auto", api_key_env: str | None = "auto",
                 json_mode: str = "auto", timeout_s: float = 60.0, retries: int = 4, backoff_s: float = 1.0,
                 max_backoff_s: float = 30.0, max_retry_after_s: float = 120.0, max_requests: int | None = None,
                 temperature: float | None = 0.0, max_tokens: int | None = 400, detail: str | None = None,
                 extra_body: dict | None = None, seed: int = 0, rate_limit: float | None = None,
                 rate_limiter=None, budget: RequestBudget | str | None = "shared", sleep=time.sleep):
        if not isinstance(base_url, str) or not re.match(r"^https?://[^/\s]+", base_url):
            raise ValueError(f"base_url: expected http(s)://host[:port][/path], got {base_url!r}")
        if server not in ("auto",) + SERVERS:
            raise ValueError(f"server: expected auto or one of {', '.join(SERVERS)}, got {server!r}")
        if json_mode not in JSON_MODES:
            raise ValueError(f"json_mode: expected one of {', '.join(JSON_MODES)}, got {json_mode!r}")
        if detail not in (None, "auto", "low", "high"):
            raise ValueError(f"detail: expected auto, low or high, got {detail!r}")
        for name, v in (("timeout_s", timeout_s), ("backoff_s", backoff_s), ("max_backoff_s", max_backoff_s),
                        ("max_retry_after_s", max_retry_after_s)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0) or (name == "timeout_s" and v <= 0):
                raise ValueError(f"{name}: expected a non-negative number of seconds, got {v!r}")
        if not isinstance(retries, int) or retries < 0:
            raise ValueError(f"retries: expected an integer >= 0, got {retries!r}")
        if max_requests is not None and (not isinstance(max_requests, int) or max_requests < 0):
            raise ValueError(f"max_requests: expected an integer >= 0, got {max_requests!r}")
        if api_key_env is not None and not (isinstance(api_key_env, str) and _ENV_NAME.match(api_key_env)):
            # never echo the value: it may be the key itself, given by mistake
            raise ValueError("api_key_env: expected the NAME of an environment variable (letters, digits, _), "
                             "not the key itself")
        self.base_url = base_url.rstrip("/")
        self.model = model
        self.server = detect_server(base_url) if server == "auto" else server
        self.native_ollama = self.server == "ollama" and not self.base_url.endswith("/v1")
        # the variable whose value is sent (None: no key); "auto" names OPENAI_API_KEY for api.openai.com only
        self.api_key_env = default_api_key_env(self.base_url) if api_key_env == "auto" else api_key_env
        self.json_mode = json_mode
        self.timeout_s = float(timeout_s)
        self.retries = retries
        self.backoff_s = float(backoff_s)
        self.max_backoff_s = float(max_backoff_s)
        self.max_retry_after_s = float(max_retry_after_s)
        self.max_requests = max_requests
        self.temperature = temperature
        self.max_tokens = max_tokens
        self.detail = detail
        self.extra_body = dict(extra_body or {})
        self.seed = seed
        self._sleep = sleep
        if rate_limiter is not None and not callable(getattr(rate_limiter, "acquire", None)):
            raise ValueError("rate_limiter: expected an object with an acquire() method")
        self.rate_limit = rate_limit
        self.limiter = rate_limiter if rate_limiter is not None else (
            shared_rate_limiter(float(rate_limit)) if rate_limit is not None else None)
        self.requests_sent = 0  # by this client
        if budget == "shared":
            self.budget = shared_request_budget(self.base_url, model, max_requests)
        elif budget is None or budget == "own":
            self.budget = RequestBudget(max_requests)
        elif callable(getattr(budget, "take", None)):
            self.budget = budget
        else:
            raise ValueError(f"budget: expected shared, own or an object with take(), got {budget!r}")
        self.json_downgraded = False  # auto mode: the server refused the constraint once; now prompt-only
        host = (urllib.parse.urlsplit(self.base_url).hostname or "").lower()
        # loopback servers never go through an environment proxy
        proxies = {} if host in _LOOPBACK else None
        self._opener = urllib.request.build_opener(urllib.request.ProxyHandler(proxies), _NoAuthAcrossOrigins(),
                                                   urllib.request.HTTPSHandler(context=_ssl_context()))
        self.preflight: dict | None = None  # what check() found

    # ------------------------------------------------------------------ request shape
    @property
    def host_is_openai(self) -> bool:
        return (urllib.parse.urlsplit(self.base_url).hostname or "").lower().endswith("api.openai.com")

    @property
    def endpoint(self) -> str:
        return self.base_url + ("/api/chat" if self.native_ollama else "/chat/completions")

    def describe(self) -> dict:
        """What a result records about the client (never the key itself)."""
        return {"base_url": self.base_url, "model": self.model, "server": self.server,
                "protocol": "ollama-native" if self.native_ollama else "openai-chat",
                "api_key_env": self.api_key_env, "api_key_sent": self.key_sent, "json_mode": self.json_mode,
                "timeout_s": self.timeout_s, "retries": self.retries, "max_requests": self.max_requests,
                "temperature": self.temperature, "max_tokens": self.max_tokens, "rate_limit": self.rate_limit}

    def _messages(self, messages: list[dict]) -> list[dict]:
        out = []
        for m in messages:
            parts = m["parts"] if isinstance(m.get("parts"), list) else [m.get("parts", "")]
            if self.native_ollama:
                text = "\n".join(p for p in parts if isinstance(p, str))
                msg = {"role": m["role"], "content": text}
                imgs = [base64.b64encode(p.data).decode("ascii") for p in parts if isinstance(p, Image)]
                if imgs:
                    msg["images"] = imgs
                out.append(msg)
                continue
            if all(isinstance(p, str) for p in parts):
                out.append({"role": m["role"], "content": "\n".join(parts)})
                continue
            content = []
            for p in parts:
                if isinstance(p, Image):
                    iu = {"url": data_url(p.data, p.mime)}
                    if self.detail:
                        iu["detail"] = self.detail
                    content.append({"type": "image_url", "image_url": iu})
                else:
                    content.append({"type": "text", "text": str(p)})
            out.append({"role": m["role"], "content": content})
        return out

    def build_body(self, messages: list[dict], schema: dict | None, *, constrain: bool) -> dict:
        body: dict = {"model": self.model, "messages": self._messages(messages)}
        if self.native_ollama:
            body["stream"] = False
            opts = {}
            if self.temperature is not None:
                opts["temperature"] = self.temperature
            if self.max_tokens is not None:
                opts["num_predict"] = self.max_tokens
            opts["seed"] = self.seed
            body["options"] = opts
        else:
            if self.temperature is not None:
                body["temperature"] = self.temperature
            if self.max_tokens is not None:
                body["max_tokens"] = self.max_tokens
            if self.server != "openai":
                body["seed"] = self.seed  # local servers sample reproducibly with a seed
        if constrain and schema is not None:
            body.update(json_constraint(self.server, schema, native_ollama=self.native_ollama))
        body.update(self.extra_body)
        return body

    @property
    def key_sent(self) -> bool:
        """Whether requests carry a key now (the named variable is set)."""
        return bool(self.api_key_env and os.environ.get(self.api_key_env))

    def _headers(self, json_body: bool = True) -> dict:
        h = {"Accept": "application/json"}
        if json_body:
            h["Content-Type"] = "application/json"
        key = os.environ.get(self.api_key_env) if self.api_key_env else None
        if key:
            h["Authorization"] = "Bearer " + key
        return h

    # ------------------------------------------------------------------ the check before a run
    def _probe(self, url: str, body: dict | None) -> tuple[int | None, bytes | str]:
        """One request, no retries: (HTTP status, body) or (None, why it failed)."""
        data = None if body is None else json.dumps(body).encode("utf-8")
        req = urllib.request.Request(url, data=data, headers=self._headers(json_body=body is not None),
                                     method="GET" if body is None else "POST")
        try:
            with self._opener.open(req, timeout=self.timeout_s) as resp:
                return resp.status, resp.read()
        except urllib.error.HTTPError as exc:
            try:
                detail = exc.read(400).decode("utf-8", "replace").strip().replace("\n", " ")
            except Exception:  # noqa: BLE001 - the body is only for the message
                detail = ""
            return exc.code, detail
        except (TimeoutError, socket.timeout):
            return None, f"timed out after {self.timeout_s:g} s"
        except (urllib.error.URLError, ConnectionError, OSError, http.client.HTTPException) as exc:
            return None, str(getattr(exc, "reason", None) or f"{type(exc).__name__}: {exc}")

    def _listed(self, raw) -> bool:
        try:
            body = json.loads(raw)
            if self.native_ollama:
                names = {m.get(k) for m in body.get("models", []) for k in ("name", "model")}
            else:
                names = {m.get("id") for m in body.get("data", [])}
        except (ValueError, TypeError, AttributeError):
            return False
        return self.model in names

    def check(self) -> dict:
        """Ask the server once before a run: ``GET {base}/models`` (Ollama's native API: ``/api/tags``);
        when that is not served (404/405 there is no proof of a bad URL) or does not list the model, one
        chat request with a one-token answer. A 401 or 403 anywhere, or a 404 of the chat request, raises
        :class:`VLMConfigError` (one line naming the URL and the status). Anything else (unreachable, 5xx,
        429, another 4xx) proves nothing about the configuration: returned with ``ok`` None, and the run's
        planner falls back while it lasts. Not counted in ``requests_sent`` nor taken from the budget."""
        models_url = self.base_url + ("/api/tags" if self.native_ollama else "/models")
        st, got = self._probe(models_url, None)
        if st in (401, 403):
            raise VLMConfigError(f"{models_url}: HTTP {st}" + (f": {str(got)[:160]}" if got else "")
                                 + f" ({_config_hint(st, self.api_key_env)})", status=st)
        if st == 200 and self._listed(got):
            self.preflight = {"ok": True, "via": "models", "url": models_url, "status": st}
            return self.preflight
        ping = {"role": "user", "parts": ["Reply with the single word OK."]}
        body = self.build_body([ping], None, constrain=False)
        if self.native_ollama:
            body["options"]["num_predict"] = 1
        else:
            body["max_tokens"] = 1
        st, got = self._probe(self.endpoint, body)
        if st in (401, 403, 404):
            raise VLMConfigError(f"{self.endpoint}: HTTP {st}" + (f": {str(got)[:160]}" if got else "")
                                 + f" ({_config_hint(st, self.api_key_env)})", status=st)
        ok = True if st == 200 else None
        why = "" if st == 200 else (f"HTTP {st}" + (f": {str(got)[:160]}" if got else "") if st else str(got))
        self.preflight = {"ok": ok, "via": "chat", "url": self.endpoint, "status": st, "detail": why}
        return self.preflight

    # ------------------------------------------------------------------ answer shape
    def _parse_response(self, raw: bytes) -> tuple[str, int, int, bool]:
        try:
            body = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            raise VLMError(f"response is not JSON: {raw[:80]!r}", retryable=True) from None
        if not isinstance(body, dict):
            raise VLMError("response is not a JSON object", retryable=True)
        if isinstance(body.get("error"), (dict, str)):
            err = body["error"]
            raise VLMError(f"server error: {err.get('message') if isinstance(err, dict) else err}", retryable=True)
        try:
            if self.native_ollama:
                text = body["message"]["content"]
                pt, ct = body.get("prompt_eval_count"), body.get("eval_count")
            else:
                msg = body["choices"][0]["message"]
                text = msg.get("content")
                if isinstance(text, list):  # content parts
                    text = "".join(p.get("text", "") for p in text if isinstance(p, dict))
                if text is None:
                    text = msg.get("refusal") or ""
                usage = body.get("usage") or {}
                pt, ct = usage.get("prompt_tokens"), usage.get("completion_tokens")
        except (KeyError, IndexError, TypeError, AttributeError):
            raise VLMError("response has no message content", retryable=True) from None
        reported = isinstance(pt, int) and isinstance(ct, int)
        return str(text), int(pt or 0), int(ct or 0), reported

    # ------------------------------------------------------------------ the call
    def _backoff(self, attempt: int) -> float:
        return min(self.max_backoff_s, self.backoff_s * (2.0 ** attempt))

    def chat(self, messages: list[dict], schema: dict | None = None) -> ChatResult:
        """Send one chat request (with retries); the answer text and usage, or :class:`VLMError`
        whose ``result`` attribute holds the :class:`ChatResult` so far (requests, errors, waits)."""
        t0 = time.perf_counter()
        res = ChatResult(text="")
        try:
            return self._chat(messages, schema, res, t0)
        except VLMError as exc:
            res.latency_s = time.perf_counter() - t0
            exc.result = res  # type: ignore[attr-defined]
            raise

    def _chat(self, messages, schema, res: ChatResult, t0: float) -> ChatResult:
        attempt = 0
        while True:
            constrain = schema is not None and self.json_mode != "none" and not self.json_downgraded
            if not self.budget.take():
                res.latency_s = time.perf_counter() - t0
                raise VLMBudgetExceeded(f"request budget spent ({getattr(self.budget, 'limit', '?')} requests)")
            if self.limiter is not None:
                res.rate_wait_s += float(self.limiter.acquire() or 0.0)
            body = json.dumps(self.build_body(messages, schema, constrain=constrain)).encode("utf-8")
            req = urllib.request.Request(self.endpoint, data=body, headers=self._headers(), method="POST")
            self.requests_sent += 1
            res.requests += 1
            retry_after = None
            try:
                with self._opener.open(req, timeout=self.timeout_s) as resp:
                    raw = resp.read()
                text, pt, ct, reported = self._parse_response(raw)
                res.text, res.prompt_tokens, res.completion_tokens = text, pt, ct
                res.usage_reported = reported
                res.latency_s = time.perf_counter() - t0
                return res
            except urllib.error.HTTPError as exc:
                status = exc.code
                try:
                    detail = exc.read(400).decode("utf-8", "replace").strip().replace("\n", " ")
                except Exception:  # noqa: BLE001 - the body is only for the message
                    detail = ""
                retry_after = parse_retry_after(exc.headers.get("Retry-After") if exc.headers else None)
                line = f"HTTP {status}" + (f": {detail[:160]}" if detail else "")
                res.errors.append(line)
                if status in (401, 403, 404):
                    raise VLMConfigError(f"{self.endpoint}: {line} ({_config_hint(status, self.api_key_env)})",
                                         status=status) from None
                low = detail.lower()
                if status in (400, 413, 422) and _TOO_MANY_IMAGES.search(low):
                    raise VLMTooManyImages(f"{self.endpoint}: {line} (the server takes fewer images per request: "
                                           f"--vlm-single-image on or auto with --vlm-images stitched, or start "
                                           f"vLLM with --limit-mm-per-prompt)", status=status) from None
                if (status in (400, 422) and constrain and self.json_mode == "auto" and not self.json_downgraded
                        and any(k in low for k in _CONSTRAINT_WORDS)):
                    # the server does not take this JSON constraint: ask again with the prompt alone
                    self.json_downgraded = True
                    res.json_downgraded = True
                    continue
                if not (status == 429 or status == 408 or status >= 500):
                    res.latency_s = time.perf_counter() - t0
                    raise VLMError(f"{self.endpoint}: {line}", status=status) from None
            except VLMError as exc:  # a 200 whose body is unusable
                res.errors.append(str(exc))
                if not exc.retryable:
                    raise
            except (TimeoutError, socket.timeout):
                res.errors.append(f"timed out after {self.timeout_s:g} s")
            except (urllib.error.URLError, ConnectionError, OSError, http.client.HTTPException) as exc:
                reason = getattr(exc, "reason", None) or f"{type(exc).__name__}: {exc}"
                res.errors.append(f"connection failed: {reason}")
            # a retryable failure
            if attempt >= self.retries:
                res.latency_s = time.perf_counter() - t0
                raise VLMError(f"{self.endpoint}: gave up after {res.requests} requests; last: {res.errors[-1]}",
                               retryable=True)
            wait = self._backoff(attempt)
            if retry_after is not None:
                wait = max(wait, min(retry_after, self.max_retry_after_s))
            res.waits_s.append(wait)
            res.retries += 1
            attempt += 1
            self._sleep(wait)


# ---------------------------------------------------------------------------- the repair pass

_THINK = re.compile(r"<think>.*?</think>", re.S | re.I)
_FENCE = re.compile(r"```[ \t]*([A-Za-z0-9_-]*)[ \t]*\n?(.*?)```", re.S)
_CHOICE_TEXT = re.compile(r"^\s*(?:option|choice|direction|view|image|no\.?|number)?"
                          r"\s*[#:(\[]?\s*(\d+)\s*[)\].:]?\s*$", re.I)
_CHOICE_RE = re.compile(r"""["']?\bchoice["']?\s*[:=]\s*["'\[(]?"""
                        r"""\s*(?:option|direction|view|image)?\s*[#:]?\s*(\d+)""", re.I)
_REASON_RE = re.compile(r"""["']?\breason(?:ing)?["']?\s*[:=]\s*(["'])(.*?)\1\s*(?:[,}\n]|$)""", re.I | re.S)
_BARE = re.compile(r"^\W*(?:option|choice|direction|view)?\s*(\d+)\W*$", re.I)
_CHOICE_KEYS = ("choice", "option", "answer", "selected_option", "selection", "direction")
_REASON_KEYS = ("reason", "reasoning", "explanation", "rationale", "thought", "thoughts")


@dataclasses.dataclass
class ParsedAnswer:
    choice: int | None  # 1-based, validated to 1..n; None when unusable
    reason: str = ""
    repairs: list = dataclasses.field(default_factory=list)  # what the repair pass had to do
    error: str | None = None  # why the answer is unusable


def _to_dict(s: str, repairs: list) -> dict | None:
    try:
        v = json.loads(s)
        return v if isinstance(v, dict) else None
    except (json.JSONDecodeError, ValueError):
        pass
    try:
        v = ast.literal_eval(s)  # single-quoted Python dicts, True/None
        if isinstance(v, dict):
            repairs.append("python-literal")
            return v
    except (ValueError, SyntaxError, MemoryError, RecursionError, TypeError):
        pass
    fixed = (s.replace("\u201c", '"').replace("\u201d", '"').replace("\u2018", "'").replace("\u2019", "'"))
    fixed = re.sub(r",\s*([}\]])", r"\1", fixed)  # trailing commas
    if '"' not in fixed:
        fixed = fixed.replace("'", '"')
    fixed = re.sub(r"([{,]\s*)([A-Za-z_][A-Za-z0-9_]*)\s*:", r'\1"\2":', fixed)  # bare keys
    try:
        v = json.loads(fixed)
        if isinstance(v, dict):
            repairs.append("quotes-commas")
            return v
    except (json.JSONDecodeError, ValueError):
        pass
    return None


def _choice_value(v, repairs: list) -> int | None:
    if isinstance(v, bool):
        return None
    if isinstance(v, int):
        return v
    if isinstance(v, float) and v.is_integer():
        repairs.append("choice-float")
        return int(v)
    if isinstance(v, (list, tuple)) and len(v) == 1:
        repairs.append("choice-list")
        return _choice_value(v[0], repairs)
    if isinstance(v, str):
        m = _CHOICE_TEXT.match(v)
        if m:
            if not v.strip().isdigit():
                repairs.append("choice-text")
            return int(m.group(1))
    return None


def parse_answer(text: str | None, n_options: int) -> ParsedAnswer:
    """Read ``{"Reason": ..., "Choice": k}`` from what a VLM really answered, repairing what can be.

    Handles ``<think>`` blocks, code fences, prose around the object, single-quoted Python dicts,
    trailing commas, bare keys, ``"Choice": "Option 3"`` / ``"3"`` / ``3.0`` / ``[3]``, and as a last
    resort a ``Choice: 3`` pattern or a bare ``Option 3``. A choice outside ``1..n_options`` is
    unusable (the caller may re-ask). ``repairs`` lists every fix applied.
    """
    repairs: list[str] = []
    s = (text or "").strip()
    if not s:
        return ParsedAnswer(None, "", repairs, "empty answer")
    if s.lower().startswith("<think>") and "</think>" not in s.lower():
        return ParsedAnswer(None, "", ["think-block"], "answer cut off inside its <think> block (raise max_tokens)")
    if _THINK.search(s) or "</think>" in s.lower():
        s = _THINK.sub("", s)
        if "</think>" in s.lower():
            s = s[s.lower().rfind("</think>") + len("</think>"):]
        s = s.strip()
        repairs.append("think-block")
    fences = [m.group(2) for m in _FENCE.finditer(s)]
    if fences:
        inner = next((f for f in fences if "{" in f), fences[0])
        s = inner.strip()
        repairs.append("code-fence")
    obj = None
    lo, hi = s.find("{"), s.rfind("}")
    if lo >= 0 and hi > lo:
        if s[:lo].strip() or s[hi + 1:].strip():
            repairs.append("prose-around")
        obj = _to_dict(s[lo:hi + 1], repairs)
    choice = None
    reason = ""
    if obj is not None:
        low = {str(k).strip().lower(): v for k, v in obj.items()}
        ck = next((k for k in _CHOICE_KEYS if k in low), None)
        rk = next((k for k in _REASON_KEYS if k in low), None)
        if rk is not None:
            reason = str(low[rk]).strip()
        if ck is not None:
            if ck != "choice":
                repairs.append(f"key-{ck}")
            choice = _choice_value(low[ck], repairs)
            if choice is None:
                return ParsedAnswer(None, reason, repairs, f"choice {low[ck]!r} is not an option number")
    if choice is None:
        m = _CHOICE_RE.search(s)
        if m:
            choice = int(m.group(1))
            repairs.append("regex")
            if not reason:
                r = _REASON_RE.search(s)
                reason = r.group(2).strip() if r else ""
        else:
            b = _BARE.match(s)
            if b:
                choice = int(b.group(1))
                repairs.append("bare-number")
    if choice is None:
        return ParsedAnswer(None, reason, repairs, f"no choice found in {s[:60]!r}")
    if not 1 <= choice <= n_options:
        return ParsedAnswer(None, reason, repairs, f"choice {choice} out of range 1..{n_options}")
    return ParsedAnswer(choice, reason, repairs, None)
