"""ASGI middleware: request ids, logs and metrics; the API key check; the request body size limit."""

from __future__ import annotations

import hmac
import logging
import re
import time
import uuid

from starlette.datastructures import Headers
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.service.errors import error_response
from app.service.logs import job_id_var, request_id_var

access_log = logging.getLogger("tensor_coord.access")

_JOB_PATH = re.compile(r"/jobs/([A-Za-z0-9_-]{1,64})(?:/|$)")
_REQUEST_ID = re.compile(r"[A-Za-z0-9._-]{1,100}")


def is_public_path(path: str) -> bool:
    """Paths served without the API key: the health check and the dashboard's pages and static files."""
    return path in ("/", "/health", "/favicon.ico") or path.startswith(("/static/", "/dashboard"))


class ApiKeyMiddleware:
    def __init__(self, app: ASGIApp, api_key: str):
        self.app = app
        self.expected = f"Bearer {api_key}".encode()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] == "OPTIONS" or is_public_path(scope["path"]):
            return await self.app(scope, receive, send)
        given = Headers(scope=scope).get("authorization", "").encode()
        if hmac.compare_digest(given, self.expected):
            return await self.app(scope, receive, send)
        msg = "missing or wrong API key: send 'Authorization: Bearer <key>'"
        response = error_response(401, ["header", "Authorization"], msg, "unauthorized", {"WWW-Authenticate": "Bearer"})
        await response(scope, receive, send)


class BodySizeLimitMiddleware:
    """413 for a request body over ``max_body_bytes``: at once from the Content-Length header, or as soon
    as a body sent without one (chunked) grows past the limit while it streams in."""

    def __init__(self, app: ASGIApp, max_body_bytes: int):
        self.app = app
        self.max_body_bytes = max_body_bytes

    def _too_large(self):
        msg = f"the request body is larger than the limit of {self.max_body_bytes} bytes"
        return error_response(413, ["body"], msg, "too_large")

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        declared = Headers(scope=scope).get("content-length")
        if declared is not None and not declared.isdigit():
            msg = f"{declared!r} is not a valid Content-Length"
            return await error_response(400, ["header", "Content-Length"], msg, "value_error")(scope, receive, send)
        if declared is not None and int(declared) > self.max_body_bytes:
            return await self._too_large()(scope, receive, send)

        received = 0
        rejected = False
        started = False

        async def limited_receive() -> Message:
            nonlocal received, rejected
            if rejected:
                return {"type": "http.disconnect"}
            message = await receive()
            if message["type"] == "http.request" and not started:
                received += len(message.get("body", b""))
                if received > self.max_body_bytes:
                    rejected = True  # answer now; the app sees a disconnected client and its reply is dropped
                    await self._too_large()(scope, receive, send)
                    return {"type": "http.disconnect"}
            return message

        async def guarded_send(message: Message) -> None:
            nonlocal started
            if rejected:
                return
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        await self.app(scope, limited_receive, guarded_send)


class RequestContextMiddleware:
    """Gives every request an id (the caller's ``X-Request-ID`` when it is a plain token, else a new one),
    echoed in the response; sets the request and job ids for the logs; logs one access line and counts the
    request in the server's metrics."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        given = Headers(scope=scope).get("x-request-id", "")
        request_id = given if _REQUEST_ID.fullmatch(given) else uuid.uuid4().hex
        job = _JOB_PATH.search(scope["path"])
        request_token = request_id_var.set(request_id)
        job_token = job_id_var.set(job.group(1) if job else None)
        started = time.perf_counter()
        status = 500

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                message.setdefault("headers", [])
                message["headers"] = [*message["headers"], (b"x-request-id", request_id.encode())]
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        finally:
            seconds = time.perf_counter() - started
            route = getattr(scope.get("route"), "path", None) or "(unmatched)"
            access_log.info("%s %s %d %.1f ms", scope["method"], scope["path"], status, seconds * 1000)
            services = getattr(scope["app"].state, "services", None) if "app" in scope else None
            if services is not None:
                services.metrics.http_requests.labels(scope["method"], route, str(status)).inc()
                services.metrics.http_duration.labels(scope["method"], route).observe(seconds)
            request_id_var.reset(request_token)
            job_id_var.reset(job_token)
