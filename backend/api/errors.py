"""One mapping from domain errors to HTTP errors, so every route answers bad input the same way."""

from __future__ import annotations

from fastapi import HTTPException, Request
from fastapi.responses import JSONResponse

from backend.demonstrations import BundleError, BundleTooLargeError
from backend.learning.evaluation import EvaluationInputError
from backend.learning.policy import PolicyInputError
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
STATUS_OF_ERROR: dict[type[BaseException], int] = {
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


async def api_error_handler(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ApiError)
    body: dict[str, object] = {"detail": exc.detail}
    if exc.path:
        body["path"] = exc.path
    return JSONResponse(status_code=exc.status_code, content=body)
