"""A small OpenAI-protocol chat-completions server on 127.0.0.1, for tests and benchmarks.

It answers ``POST /v1/chat/completions`` (and ``/chat/completions``) from a scripted queue of
:class:`Reply` (or plain strings: the content), or from a callable that picks the reply from the request
JSON. A reply can be a completion (cut at its token limit, a refusal, with reasoning and cached tokens), an
HTTP error (500, 429 ... with a short ``retry-after-ms`` so the SDK's retries are fast; :data:`ERRORS` holds
the real API's bodies and codes) or a delay. Every request body is kept in ``requests``.

Given ``key`` and ``models``, it checks each request as OpenAI's API does before any script: a wrong key is a
401 ``invalid_api_key``, an unknown model a 404 ``model_not_found``, and a reasoning model (``models[name]``
is ``"reasoning"``) answers 400 ``unsupported_parameter`` to ``max_tokens`` and ``unsupported_value`` to a
``temperature`` other than 1.

In a test::

    with OpenAIServer(["{\\"actions\\": [...]}", Reply(status=500)]) as server:
        monkeypatch.setenv("OPENAI_BASE_URL", server.base_url)

As a process (``python -m tests.openai_server --book answers.json --delay 0.2``) it prints its base URL on
the first line of stdout and answers each request with the content of the first entry of the book (a JSON
object ``{substring: content}``) whose substring occurs in the last user message.
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any


@dataclass
class Reply:
    content: str | None = ""
    status: int = 200
    delay: float = 0.0
    prompt_tokens: int = 10
    completion_tokens: int = 5
    body: str | None = None  # sent as is instead of a chat completion (a broken endpoint)
    headers: dict[str, str] | None = None  # for an error: instead of a 5 ms retry-after-ms
    error: dict[str, Any] | None = None  # for an error: the body's "error" object
    finish_reason: str = "stop"
    refusal: str | None = None
    reasoning_tokens: int | None = None
    cached_tokens: int | None = None


def api_error(message: str, code: str | None, param: str | None = None, kind: str = "invalid_request_error") -> dict:
    return {"message": message, "type": kind, "param": param, "code": code}


# The real API's answers, as OpenAI sends them.
ERRORS = {
    "invalid_api_key": Reply(
        status=401,
        error=api_error(
            "Incorrect API key provided: sk-test-***cret. You can find your API key at "
            "https://platform.openai.com/account/api-keys.",
            "invalid_api_key",
        ),
    ),
    "model_not_found": Reply(
        status=404,
        error=api_error("The model `gpt-4oo` does not exist or you do not have access to it.", "model_not_found"),
    ),
    "max_tokens": Reply(
        status=400,
        error=api_error(
            "Unsupported parameter: 'max_tokens' is not supported with this model. "
            "Use 'max_completion_tokens' instead.",
            "unsupported_parameter",
            "max_tokens",
        ),
    ),
    "temperature": Reply(
        status=400,
        error=api_error(
            "Unsupported value: 'temperature' does not support 0.2 with this model. "
            "Only the default (1) value is supported.",
            "unsupported_value",
            "temperature",
        ),
    ),
    "response_format": Reply(
        status=400,
        error=api_error(
            "Invalid parameter: 'response_format' of type 'json_schema' is not supported with this model.",
            None,
            "response_format",
        ),
    ),
    "context_length": Reply(
        status=400,
        error=api_error(
            "This model's maximum context length is 8192 tokens. However, your messages resulted in 9120 tokens.",
            "context_length_exceeded",
            "messages",
        ),
    ),
    "rate_limited": Reply(
        status=429,
        error=api_error(
            "Rate limit reached for gpt-4o in organization org-test on tokens per min (TPM): Limit 30000, "
            "Used 30000, Requested 500. Please try again in 20ms.",
            "rate_limit_exceeded",
            kind="tokens",
        ),
        headers={"retry-after": "1", "retry-after-ms": "20"},
    ),
    "overloaded": Reply(
        status=503,
        error=api_error("The server is overloaded or not ready yet.", None, kind="server_error"),
    ),
}


Script = Iterable["Reply | str"] | Callable[[dict[str, Any]], "Reply | str"]


def last_user_message(request: dict[str, Any]) -> str:
    users = [m.get("content") or "" for m in request.get("messages", []) if m.get("role") == "user"]
    return users[-1] if users else ""


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    request_queue_size = 1024  # bursts of hundreds of connections in the benchmarks


class OpenAIServer:
    """Start with ``start()`` (or ``with``); ``base_url`` ends in ``/v1``. An empty queue answers HTTP 500.

    ``responder``, when set (a callable from the request JSON to a reply), is used instead of the queue.
    """

    def __init__(
        self,
        script: Script = (),
        *,
        delay: float = 0.0,
        port: int = 0,
        key: str | None = None,
        models: dict[str, str] | None = None,
    ):
        self.key = key
        self.models = models
        self.responder = script if callable(script) else None
        self._queue: deque = deque(() if callable(script) else script)
        self.delay = delay
        self.requests: list[dict[str, Any]] = []
        self.headers: list[dict[str, str]] = []
        self.arrivals: list[float] = []  # time.time() of each request
        self.in_flight = 0  # requests received and not yet answered
        self.max_in_flight = 0  # the most ever unanswered at once
        self._lock = threading.Lock()
        self._httpd = _Server(("127.0.0.1", port), self._handler_class())
        self._thread: threading.Thread | None = None

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self._httpd.server_address[1]}/v1"

    def push(self, *replies: Reply | str) -> None:
        with self._lock:
            self._queue.extend(replies)

    def start(self) -> OpenAIServer:
        self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._httpd.shutdown()
        self._httpd.server_close()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def __enter__(self) -> OpenAIServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _refusal(self, request: dict[str, Any], headers: dict[str, str]) -> Reply | None:
        """What OpenAI's API answers before any model runs: the key, the model, the parameters it takes."""
        if self.key is not None:
            sent = {k.lower(): v for k, v in headers.items()}.get("authorization", "")
            if sent != f"Bearer {self.key}":
                return ERRORS["invalid_api_key"]
        if self.models is None:
            return None
        model = request.get("model")
        if model not in self.models:
            message = f"The model `{model}` does not exist or you do not have access to it."
            return Reply(status=404, error=api_error(message, "model_not_found"))
        if self.models[model] == "reasoning":
            if "max_tokens" in request:
                return ERRORS["max_tokens"]
            if request.get("temperature", 1) != 1:
                return ERRORS["temperature"]
        return None

    def _next_reply(self, request: dict[str, Any], headers: dict[str, str]) -> Reply:
        with self._lock:
            self.requests.append(request)
            self.headers.append(headers)
            self.arrivals.append(time.time())
            refused = self._refusal(request, headers)
            if refused is not None:
                reply = refused
            elif self.responder is not None:
                reply = self.responder(request)
            elif self._queue:
                reply = self._queue.popleft()
            else:
                reply = Reply(content=None, status=500)
        return Reply(content=reply) if isinstance(reply, str) else reply

    def _handler_class(self):
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"
            disable_nagle_algorithm = True  # headers and body go out in two writes: no 40 ms delayed-ACK stall

            def log_message(self, *args) -> None:  # quiet
                pass

            def do_POST(self) -> None:
                with server._lock:
                    server.in_flight += 1
                    server.max_in_flight = max(server.max_in_flight, server.in_flight)
                self._unanswered = True
                try:
                    self._answer()
                finally:
                    self._answered()

            def _answered(self) -> None:
                # A request stops counting as in flight before its answer goes out: once the client has the
                # answer it may send the next one, while this thread may not yet have run again.
                if self._unanswered:
                    self._unanswered = False
                    with server._lock:
                        server.in_flight -= 1

            def _answer(self) -> None:
                length = int(self.headers.get("content-length") or 0)
                try:
                    request = json.loads(self.rfile.read(length) or b"{}")
                except ValueError:
                    request = {}
                if not self.path.split("?")[0].rstrip("/").endswith("/chat/completions"):
                    self._send(404, {"error": {"message": f"no route {self.path}"}})
                    return
                reply = server._next_reply(request, dict(self.headers))
                pause = server.delay + reply.delay
                if pause:
                    time.sleep(pause)
                if reply.status != 200:
                    error = reply.error or {"message": f"scripted HTTP {reply.status}", "type": "server_error"}
                    self._send(
                        reply.status,
                        {"error": error},
                        reply.headers if reply.headers is not None else {"retry-after-ms": "5"},
                    )
                    return
                if reply.body is not None:
                    self._send(200, reply.body)
                    return
                self._send(200, completion(request.get("model", "test-model"), reply))

            def _send(self, status: int, body: dict | str, headers: dict[str, str] | None = None) -> None:
                data = (body if isinstance(body, str) else json.dumps(body)).encode()
                self._answered()
                try:
                    self.send_response(status)
                    self.send_header("content-type", "application/json")
                    self.send_header("content-length", str(len(data)))
                    for key, value in (headers or {}).items():
                        self.send_header(key, value)
                    self.end_headers()
                    self.wfile.write(data)
                except (BrokenPipeError, ConnectionResetError):  # the client gave up (a timeout test)
                    pass

        return Handler


def completion(model: str, reply: Reply) -> dict[str, Any]:
    message = {"role": "assistant", "content": reply.content, "refusal": reply.refusal}
    usage: dict[str, Any] = {
        "prompt_tokens": reply.prompt_tokens,
        "completion_tokens": reply.completion_tokens,
        "total_tokens": reply.prompt_tokens + reply.completion_tokens,
    }
    if reply.reasoning_tokens is not None:
        usage["completion_tokens_details"] = {"reasoning_tokens": reply.reasoning_tokens}
    if reply.cached_tokens is not None:
        usage["prompt_tokens_details"] = {"cached_tokens": reply.cached_tokens}
    return {
        "id": "chatcmpl-test",
        "object": "chat.completion",
        "created": int(time.time()),
        "model": model,
        "choices": [{"index": 0, "finish_reason": reply.finish_reason, "message": message}],
        "usage": usage,
    }


def book_script(book: dict[str, str]) -> Callable[[dict[str, Any]], Reply]:
    """Answer with the content of the first book entry whose key occurs in the last user message."""

    def pick(request: dict[str, Any]) -> Reply:
        text = last_user_message(request)
        for key, content in book.items():
            if key in text:
                return Reply(content=content)
        return Reply(content=None, status=500)

    return pick


# Two robots in a corridor and the answers of an LLM that ignores every constraint: the plans always
# collide in the middle cell, so a solve runs all its iterations (tests and benchmarks of long LLM jobs).
CORRIDOR = {
    "name": "corridor",
    "grid": {"width": 3, "height": 2, "obstacles": []},
    "horizon": 4,
    "agents": [{"id": "r0", "start": [0, 0], "goal": [2, 0]}, {"id": "r1", "start": [2, 0], "goal": [0, 0]}],
}
CORRIDOR_BOOK = {
    "You are Robot r0.": json.dumps({"actions": ["move-E", "move-E", "wait", "wait"]}),
    "You are Robot r1.": json.dumps({"actions": ["move-W", "move-W", "wait", "wait"]}),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--book", required=True, help="JSON file {substring: content}")
    parser.add_argument("--delay", type=float, default=0.0, help="seconds before every answer")
    parser.add_argument("--port", type=int, default=0)
    parser.add_argument("--key", help="the one API key accepted (else any)")
    parser.add_argument("--model", action="append", default=[], help="a model served (repeat; else any)")
    parser.add_argument("--reasoning-model", action="append", default=[], help="a reasoning model served")
    args = parser.parse_args()
    with open(args.book) as f:
        book = json.load(f)
    models = {name: "chat" for name in args.model} | {name: "reasoning" for name in args.reasoning_model}
    server = OpenAIServer(book_script(book), delay=args.delay, port=args.port, key=args.key, models=models or None)
    print(server.base_url, flush=True)
    try:
        server._httpd.serve_forever(poll_interval=0.05)
    except KeyboardInterrupt:
        pass


if __name__ == "__main__":
    main()


# Two robots on a 4x3 grid and the plans that solve it: what a right model answers in the end-to-end LLM tests.
TWO_ROBOTS = {
    "name": "two-robots",
    "grid": {"width": 4, "height": 3, "obstacles": [[1, 1]]},
    "horizon": 6,
    "agents": [
        {"id": "r0", "start": [0, 0], "pickups": [[2, 0]], "goal": [3, 0]},
        {"id": "r1", "start": [3, 2], "goal": [0, 2]},
    ],
}
TWO_ROBOT_PLANS = {
    "r0": ["move-E", "move-E", "pick-up", "move-E", "put-down", "wait"],
    "r1": ["move-W", "move-W", "move-W", "wait", "wait", "wait"],
}


def answer_two_robots(request) -> str:
    robot = "r1" if "You are Robot r1" in last_user_message(request) else "r0"
    return json.dumps({"actions": TWO_ROBOT_PLANS[robot]})
