"""One mapping from domain errors to HTTP errors, so every route answers bad input the same way."""

from __future__ import annotations

from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import DBAPIError

from backend.demonstrations import BundleError, BundleTooLargeError
from backend.learning.evaluation import EvaluationInputError
from backend.learning.states import PolicyInputError
from backend.services.jobs import JobNotFoundError, TooManyJobsError
from backend.services.live import LiveConflictError, LiveInputError, LiveSessionNotFoundError
from backend.services.models import ActionNotFoundError, ModelNotFoundError, NothingToLearnError
from backend.services.participants import ParticipantNotFoundError
from backend.services.policy import (
    DecisionConflictError,
    DecisionNotFoundError,
    ModelWithdrawnError,
    OnlineEntryNotFoundError,
    SuggestionNotFoundError,
)
from backend.services.robot import RobotCommandError, RobotUnavailableError
from backend.services.sessions import SessionExistsError, SessionNotFoundError
from backend.services.users import (
    InvalidUserError,
    TokenNotFoundError,
    UserExistsError,
    UserNotFoundError,
)

# Later services register their own error types here (e.g. a model that is not found -> 404).
STATUS_OF_ERROR: dict[type[Exception], int] = {
    BundleTooLargeError: 413,
    BundleError: 422,
    SessionExistsError: 409,
    SessionNotFoundError: 404,
    ModelNotFoundError: 404,
    ActionNotFoundError: 404,
    JobNotFoundError: 404,
    NothingToLearnError: 422,
    TooManyJobsError: 429,
    UserExistsError: 409,
    UserNotFoundError: 404,
    InvalidUserError: 422,
    TokenNotFoundError: 404,
    ParticipantNotFoundError: 404,
    PolicyInputError: 422,
    EvaluationInputError: 422,
    SuggestionNotFoundError: 404,
    DecisionNotFoundError: 404,
    OnlineEntryNotFoundError: 404,
    DecisionConflictError: 409,
    ModelWithdrawnError: 409,
    RobotUnavailableError: 503,
    RobotCommandError: 409,
    LiveSessionNotFoundError: 404,
    LiveConflictError: 409,
    LiveInputError: 422,
}


class ApiError(HTTPException):
    def __init__(self, status_code: int, detail: str, path: str | None = None) -> None:
        super().__init__(status_code=status_code, detail=detail)
        self.path = path


def http_error(exc: BaseException) -> HTTPException:
    """Translate a domain error; anything unknown is re-raised (a bug, not bad input)."""
    if isinstance(exc, HTTPException):
        return exc
    for kind in type(exc).__mro__:
        if kind in STATUS_OF_ERROR:
            return ApiError(STATUS_OF_ERROR[kind], str(exc), getattr(exc, "path", None) or None)
    raise exc


async def domain_error_handler(_request: Request, exc: Exception) -> JSONResponse:
    """A domain error raised by a service, answered with its status from the table."""
    err = http_error(exc)
    assert isinstance(err, ApiError)
    return await api_error_handler(_request, err)


def install_domain_error_handlers(app: FastAPI) -> None:
    """Answer every error type in :data:`STATUS_OF_ERROR` (routers register theirs at import),
    so routes just call their service: no try/except per route."""
    for kind in STATUS_OF_ERROR:
        app.add_exception_handler(kind, domain_error_handler)


async def api_error_handler(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ApiError)
    body: dict[str, object] = {"detail": exc.detail}
    if exc.path:
        body["path"] = exc.path
    return JSONResponse(status_code=exc.status_code, content=body)


def _place(loc: tuple | list) -> str:
    """``("body", "history", 0)`` -> ``body.history[0]``."""
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


async def validation_error_handler(_request: Request, exc: Exception) -> JSONResponse:
    """Request validation errors in the documented error shape (``ErrorOut``: one ``detail``
    string naming the field and where), not FastAPI's list."""
    assert isinstance(exc, RequestValidationError)
    errors = list(exc.errors())
    detail = "; ".join(f"{_place(e.get('loc', ()))}: {e.get('msg', 'invalid')}" for e in errors)
    body: dict[str, object] = {"detail": detail or "invalid request"}
    if errors:
        body["path"] = _place(errors[0].get("loc", ()))
    return JSONResponse(status_code=422, content=body)


def _out_of_range(exc: BaseException) -> bool:
    """A number too large for the store's integer columns: SQLite binds at most 64 bits,
    PostgreSQL's INTEGER 32. It comes from the request (an id, a limit), so it is bad input."""
    if isinstance(exc, OverflowError):
        return "too large to convert to SQLite INTEGER" in str(exc)
    if isinstance(exc, DBAPIError):
        from psycopg.errors import NumericValueOutOfRange

        return isinstance(exc.orig, NumericValueOutOfRange)
    return False


async def out_of_range_handler(_request: Request, exc: Exception) -> JSONResponse:
    if not _out_of_range(exc):
        raise exc
    return JSONResponse(
        status_code=422,
        content={"detail": "a number in the request is out of range (ids and counts are 32-bit)"},
    )


def install_request_error_handlers(app: FastAPI) -> None:
    """Bad requests answer 422 in the documented ``ErrorOut`` shape, and the schema says so."""
    app.add_exception_handler(RequestValidationError, validation_error_handler)
    app.add_exception_handler(OverflowError, out_of_range_handler)
    app.add_exception_handler(DBAPIError, out_of_range_handler)
    document_error_shape(app)


def document_error_shape(app: FastAPI) -> None:
    """Make the OpenAPI schema say what the app sends for 422: ``ErrorOut`` (see
    :func:`validation_error_handler`), where FastAPI would document its own error list."""
    from backend.api.schemas import ErrorOut

    build = app.openapi

    def openapi() -> dict:
        if app.openapi_schema:
            return app.openapi_schema
        schema = build()
        components = schema.setdefault("components", {}).setdefault("schemas", {})
        components.setdefault("ErrorOut", ErrorOut.model_json_schema())
        ref = {"$ref": "#/components/schemas/ErrorOut"}
        for ops in schema.get("paths", {}).values():
            for op in ops.values():
                answer = op.get("responses", {}).get("422")
                if answer is not None:
                    answer["content"] = {"application/json": {"schema": ref}}
        for unused in ("HTTPValidationError", "ValidationError"):
            components.pop(unused, None)
        return schema

    app.openapi = openapi  # type: ignore[method-assign]  # FastAPI's documented schema override
