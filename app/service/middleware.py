"""ASGI middleware: the API key check and the early request-size check.

The size check answers 413 from the Content-Length header before any body is read; bodies sent without
one (chunked) are counted while they stream, by FastAPI's ``max_body_size`` limit.
"""

from __future__ import annotations

import hmac

from starlette.datastructures import Headers
from starlette.types import ASGIApp, Receive, Scope, Send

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


class ContentLengthLimitMiddleware:
    def __init__(self, app: ASGIApp, max_body_bytes: int):
        self.app = app
        self.max_body_bytes = max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            declared = Headers(scope=scope).get("content-length")
            if declared is not None and (not declared.isdigit() or int(declared) > self.max_body_bytes):
                msg = f"the request body is larger than the limit of {self.max_body_bytes} bytes"
                if not declared.isdigit():
                    msg = f"{declared!r} is not a valid Content-Length"
                    response = error_response(400, ["header", "Content-Length"], msg, "value_error")
                else:
                    response = error_response(413, ["body"], msg, "too_large")
                return await response(scope, receive, send)
        await self.app(scope, receive, send)
