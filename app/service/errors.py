"""The one error shape of the API and the handlers that produce it.

Every 4xx and 5xx response body is ``{"detail": [{"loc": [...], "msg": "...", "type": "..."}]}``: ``loc`` is
the path of the offending field (``["body", "instance", "agents", 1, "start"]``, ``["path", "job_id"]``,
``["header", "Idempotency-Key"]``), empty when no single field is at fault.
"""

from __future__ import annotations

import logging
import re

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import OperationalError
from starlette.exceptions import HTTPException as StarletteHTTPException

from app.api_models import ErrorItem, ErrorResponse
from app.core.domain import DomainError

log = logging.getLogger("tensor_coord.api")

_PATH_PART = re.compile(r"\[(\d+)\]|([^.\[\]]+)")


class ApiError(Exception):
    def __init__(self, status_code: int, loc: list[str | int], msg: str, type: str, headers: dict | None = None):
        self.status_code = status_code
        self.item = ErrorItem(loc=loc, msg=msg, type=type)
        self.headers = headers
        super().__init__(msg)


def not_found(loc: list[str | int], msg: str) -> ApiError:
    return ApiError(404, loc, msg, "not_found")


def conflict(loc: list[str | int], msg: str) -> ApiError:
    return ApiError(409, loc, msg, "conflict")


def field_path(path: str) -> list[str | int]:
    """``"instance.agents[1].start"`` -> ``["instance", "agents", 1, "start"]``."""
    return [int(index) if index else name for index, name in _PATH_PART.findall(path)]


def error_body(*items: ErrorItem) -> dict:
    return ErrorResponse(detail=list(items)).model_dump()


def error_response(status_code: int, loc: list[str | int], msg: str, type: str, headers=None) -> JSONResponse:
    return JSONResponse(error_body(ErrorItem(loc=loc, msg=msg, type=type)), status_code=status_code, headers=headers)


UNREADABLE_BODY = "There was an error parsing the body"  # FastAPI's message
HTTP_ERROR_TYPES = {401: "unauthorized", 404: "not_found", 405: "method_not_allowed", 413: "too_large"}


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def _api_error(_: Request, exc: ApiError) -> JSONResponse:
        return JSONResponse(error_body(exc.item), status_code=exc.status_code, headers=exc.headers)

    @app.exception_handler(DomainError)
    async def _domain_error(_: Request, exc: DomainError) -> JSONResponse:
        return error_response(422, ["body", *field_path(exc.field)], exc.message, "value_error")

    @app.exception_handler(RequestValidationError)
    async def _validation_error(_: Request, exc: RequestValidationError) -> JSONResponse:
        items = [
            ErrorItem(
                loc=[part for part in e.get("loc", ()) if isinstance(part, (str, int))], msg=e["msg"], type=e["type"]
            )
            for e in jsonable_encoder(exc.errors())
        ]
        return JSONResponse(error_body(*items), status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        if exc.status_code == 400 and exc.detail == UNREADABLE_BODY:  # e.g. bytes that are not UTF-8
            return error_response(422, ["body"], "the body is not readable JSON or form data", "body_invalid")
        kind = HTTP_ERROR_TYPES.get(exc.status_code, "http_error")
        msg = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        return error_response(exc.status_code, [], msg, kind, headers=getattr(exc, "headers", None))

    @app.exception_handler(OperationalError)
    async def _database_unreachable(request: Request, exc: OperationalError) -> JSONResponse:
        log.warning("database error on %s %s: %s", request.method, request.url.path, exc.orig)
        return error_response(503, [], "the database cannot be reached; retry later", "unavailable")

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unexpected error on %s %s", request.method, request.url.path)
        return error_response(500, [], "internal error (logged on the server)", "internal_error")
