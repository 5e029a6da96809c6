"""ASGI middleware: the API key check and the request body size limit."""

from __future__ import annotations

import hmac

from starlette.datastructures import Headers
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from .errors import error_response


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
