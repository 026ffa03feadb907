"""A scripted, OpenAI-compatible chat-completions server on loopback, for tests (no network).

Usage (``tests/`` is on ``sys.path`` under pytest, so import it by its module name)::

    from vlm_fake_server import FakeVLMServer, answer, status, slow, raw, reply, fenced, truncated

    with FakeVLMServer([status(429, retry_after=1), status(500), answer(3, "a sink")]) as srv:
        planner = make_planner("vlm", base_url=srv.base_url, model="fake", api_key_env=None)
        ...
        srv.requests[-1].body["messages"]      # what the client sent (parsed JSON)
        srv.requests[-1].images()              # the data URLs it sent (OpenAI shape) or base64 (Ollama)

* ``FakeVLMServer(script=(), default=answer(1))`` starts an ``http.server`` in a daemon thread on
  ``127.0.0.1`` with a free port (``port=0``); ``base_url`` is ``http://127.0.0.1:PORT/v1``
  (``base_url_native`` has no ``/v1``, for Ollama's native ``/api/chat``). It is a context manager;
  ``close()`` stops it.
* Each POST takes the next scripted response; when the script is empty, ``default`` answers (a
  response, or a callable ``request -> response``). ``push(*responses)`` appends to the script.
* ``GET .../models`` (and Ollama's ``/api/tags``) lists ``models`` (default: ``[model]``); ``list_models=
  False`` answers 404 there, as servers that do not serve the listing. Other GETs answer 405.
* Modes (keyword arguments), checked before the script: ``api_key="sk-..."`` answers 401 to every
  request without ``Authorization: Bearer sk-...``; ``models=[...]`` answers 404 ("model does not
  exist", as vLLM) to a chat request for another model; ``max_images=1`` answers 400 "At most 1
  image(s) may be provided in one request." (vLLM's words) to a chat request with more images;
  ``redirect_to="http://other:port"`` answers every request with ``redirect_code`` (302) to the same
  path there.
* ``requests``: every request received, in order, as :class:`Recorded` (``method``, ``path``,
  ``headers`` as a lower-cased dict, ``body`` parsed JSON or None, ``raw`` bytes); ``chats()``: the
  POSTs only (the planner's chat requests, without the GET /models of a run's check).
* Responses: ``reply(content, prompt_tokens=120, completion_tokens=30, usage=True)`` a 200 chat
  completion (Ollama's native shape when the path is ``/api/chat``); ``answer(choice, reason)`` a
  valid ``{"Reason", "Choice"}`` reply; ``fenced(choice)``, ``single_quoted(choice)``,
  ``option_text(choice)`` (``"Choice": "Option k"``), ``prose(choice)`` common broken answers;
  ``status(code, retry_after=None, body=...)`` an HTTP error; ``slow(seconds, then=answer(1))``
  answers late (past a client's timeout); ``truncated()`` drops the connection mid-body;
  ``raw(data, status=200)`` arbitrary bytes (malformed).

Run ``python tests/vlm_fake_server.py [--port 8000]`` to serve valid answers (Choice 1) by hand.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer


@dataclasses.dataclass
class Response:
    status: int = 200
    content: str | None = None  # chat message content (status 200)
    prompt_tokens: int = 120
    completion_tokens: int = 30
    usage: bool = True
    headers: dict = dataclasses.field(default_factory=dict)
    body: bytes | None = None  # raw body instead of a chat completion
    delay_s: float = 0.0
    truncate: bool = False  # advertise a longer body than sent, then drop the connection


def reply(content: str, prompt_tokens: int = 120, completion_tokens: int = 30, usage: bool = True) -> Response:
    return Response(200, content, prompt_tokens, completion_tokens, usage)


def answer(choice, reason: str = "it looks promising", **kw) -> Response:
    return reply(json.dumps({"Reason": reason, "Choice": choice}), **kw)


def fenced(choice, reason: str = "fenced answer") -> Response:
    return reply("Here is my answer:\n```json\n" + json.dumps({"Reason": reason, "Choice": choice}) + "\n```\n")


def single_quoted(choice, reason: str = "python dict") -> Response:
    return reply(repr({"Reason": reason, "Choice": choice}))


def option_text(choice: int, reason: str = "text choice") -> Response:
    return reply(json.dumps({"Reason": reason, "Choice": f"Option {choice}"}))


def prose(choice, reason: str = "prose around") -> Response:
    return reply("Looking at the views, I would go there. " + json.dumps({"Reason": reason, "Choice": choice})
                 + " Let me know if you need more.")


def status(code: int, retry_after=None, body: str = '{"error": {"message": "scripted error"}}') -> Response:
    h = {} if retry_after is None else {"Retry-After": str(retry_after)}
    return Response(code, headers=h, body=body.encode())


def slow(seconds: float, then: Response | None = None) -> Response:
    r = dataclasses.replace(then or answer(1))
    r.delay_s = float(seconds)
    return r


def truncated(then: Response | None = None) -> Response:
    """A 200 whose connection drops in the middle of the body."""
    r = dataclasses.replace(then or answer(1))
    r.truncate = True
    return r


def raw(data: bytes | str, status: int = 200, content_type: str = "application/json") -> Response:
    return Response(status, body=data.encode() if isinstance(data, str) else data,
                    headers={"Content-Type": content_type})


@dataclasses.dataclass
class Recorded:
    path: str
    headers: dict
    raw: bytes
    body: dict | None
    time: float
    method: str = "POST"

    def images(self) -> list[str]:
        """Image payloads in the request: data URLs (OpenAI shape) or base64 strings (Ollama native)."""
        out = []
        for m in (self.body or {}).get("messages", []):
            c = m.get("content")
            if isinstance(c, list):
                out += [p["image_url"]["url"] for p in c if isinstance(p, dict) and p.get("type") == "image_url"]
            out += list(m.get("images", []))
        return out

    def texts(self) -> list[str]:
        out = []
        for m in (self.body or {}).get("messages", []):
            c = m.get("content")
            if isinstance(c, str):
                out.append(c)
            elif isinstance(c, list):
                out += [p["text"] for p in c if isinstance(p, dict) and p.get("type") == "text"]
        return out


def decode_image(url_or_b64: str) -> bytes:
    """The image bytes of a data URL (or a plain base64 string)."""
    s = url_or_b64.split(",", 1)[1] if url_or_b64.startswith("data:") else url_or_b64
    return base64.b64decode(s)


class FakeVLMServer:
    def __init__(self, script=(), default=None, host: str = "127.0.0.1", port: int = 0, model: str = "fake-vlm", *,
                 api_key: str | None = None, models: list[str] | None = None, list_models: bool = True,
                 max_images: int | None = None, redirect_to: str | None = None, redirect_code: int = 302):
        self.script = list(script)
        self.default = default if default is not None else answer(1)
        self.requests: list[Recorded] = []
        self.model = model
        self.api_key, self.models, self.list_models = api_key, models, list_models
        self.max_images, self.redirect_to, self.redirect_code = max_images, redirect_to, redirect_code
        self._lock = threading.Lock()
        outer = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args):  # quiet
                pass

            def _record(self, method: str) -> Recorded:
                n = int(self.headers.get("Content-Length") or 0)
                data = self.rfile.read(n) if n else b""
                try:
                    body = json.loads(data) if data else None
                except (json.JSONDecodeError, UnicodeDecodeError):
                    body = None
                rec = Recorded(self.path, {k.lower(): v for k, v in self.headers.items()}, data, body, time.time(),
                               method)
                with outer._lock:
                    outer.requests.append(rec)
                return rec

            def do_GET(self):  # noqa: N802
                rec = self._record("GET")
                resp = outer._mode_response(rec)
                if resp is None:
                    path = rec.path.rstrip("/")
                    if path.endswith("/models") or path.endswith("/api/tags"):
                        ids = outer.models or [outer.model]
                        listing = ({"models": [{"name": m, "model": m} for m in ids]} if path.endswith("/api/tags")
                                   else {"object": "list", "data": [{"id": m, "object": "model"} for m in ids]})
                        resp = (raw(json.dumps(listing)) if outer.list_models
                                else status(404, body='{"detail": "Not Found"}'))
                    else:
                        resp = status(405, body='{"detail": "Method Not Allowed"}')
                self._send(resp, rec)

            def do_POST(self):  # noqa: N802
                rec = self._record("POST")
                resp = outer._mode_response(rec)
                if resp is None:
                    with outer._lock:
                        resp = outer.script.pop(0) if outer.script else outer.default
                self._send(resp, rec)

            def _send(self, resp, rec):
                if callable(resp):
                    resp = resp(rec)
                if resp.delay_s:
                    time.sleep(resp.delay_s)
                payload = resp.body if resp.body is not None else outer._completion(resp, rec)
                try:
                    self.send_response(resp.status)
                    hdrs = {"Content-Type": "application/json", **resp.headers}
                    for k, v in hdrs.items():
                        self.send_header(k, v)
                    if resp.truncate:
                        self.send_header("Content-Length", str(len(payload) + 100))
                        self.close_connection = True
                        payload = payload[: len(payload) // 2]
                    else:
                        self.send_header("Content-Length", str(len(payload)))
                    self.end_headers()
                    self.wfile.write(payload)
                    self.wfile.flush()
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client gave up (timeout)

        self._httpd = ThreadingHTTPServer((host, port), Handler)
        self._httpd.daemon_threads = True
        self.port = self._httpd.server_address[1]
        self.base_url = f"http://{host}:{self.port}/v1"
        self.base_url_native = f"http://{host}:{self.port}"
        self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
        self._thread.start()

    def _mode_response(self, rec: Recorded) -> Response | None:
        """The response a mode gives before the script (None: no mode applies)."""
        if self.redirect_to is not None:
            r = Response(self.redirect_code, body=b"", headers={"Location": self.redirect_to.rstrip("/") + rec.path})
            return r
        if self.api_key is not None and rec.headers.get("authorization") != f"Bearer {self.api_key}":
            return status(401, body=json.dumps({"error": {"message": "Incorrect API key provided",
                                                          "type": "invalid_request_error", "code": "invalid_api_key"}}))
        if rec.method != "POST":
            return None
        if self.models is not None and (rec.body or {}).get("model") not in self.models:
            name = (rec.body or {}).get("model")
            return status(404, body=json.dumps({"object": "error", "message": f"The model `{name}` does not exist.",
                                                "type": "NotFoundError", "code": 404}))
        if self.max_images is not None and len(rec.images()) > self.max_images:
            return status(400, body=json.dumps({"object": "error", "message": f"At most {self.max_images} image(s) "
                                                "may be provided in one request.", "code": 400}))
        return None

    def chats(self) -> list[Recorded]:
        """The POSTs (chat requests) received, in order."""
        return [r for r in self.requests if r.method == "POST"]

    def _completion(self, r: Response, rec: Recorded) -> bytes:
        if rec.path.rstrip("/").endswith("/api/chat"):
            out = {"model": self.model, "message": {"role": "assistant", "content": r.content or ""}, "done": True}
            if r.usage:
                out.update(prompt_eval_count=r.prompt_tokens, eval_count=r.completion_tokens)
        else:
            out = {"id": f"chatcmpl-{len(self.requests)}", "object": "chat.completion", "created": 0,
                   "model": self.model,
                   "choices": [{"index": 0, "message": {"role": "assistant", "content": r.content or ""},
                                "finish_reason": "stop"}]}
            if r.usage:
                out["usage"] = {"prompt_tokens": r.prompt_tokens, "completion_tokens": r.completion_tokens,
                                "total_tokens": r.prompt_tokens + r.completion_tokens}
        return json.dumps(out).encode()

    def push(self, *responses) -> None:
        with self._lock:
            self.script.extend(responses)

    def close(self) -> None:
        self._httpd.shutdown()
        self._httpd.server_close()

    def __enter__(self) -> "FakeVLMServer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description="serve valid planner answers (Choice 1) on loopback")
    ap.add_argument("--port", type=int, default=8000)
    a = ap.parse_args()
    srv = FakeVLMServer(port=a.port)
    print(f"fake VLM server at {srv.base_url}", flush=True)
    try:
        while True:
            time.sleep(1)
    except KeyboardInterrupt:
        srv.close()
