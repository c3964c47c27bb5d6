"""Typed dependencies the routes declare: settings, a database session, the caller."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, HTTPException, Request
from sqlalchemy.orm import Session
from starlette.requests import HTTPConnection

from backend.config import Settings
from backend.db.session import open_session
from backend.services.users import Principal

# The dependencies that only read what is already in memory are ``async``: FastAPI runs a plain
# ``def`` dependency on a worker thread, and a hop there and back per dependency per request
# is most of a cheap request's time on a busy machine.


async def get_app_settings(request: Request) -> Settings:
    return request.app.state.settings


SettingsDep = Annotated[Settings, Depends(get_app_settings)]


def get_db(settings: SettingsDep) -> Iterator[Session]:
    """A session per request; whatever the handler did not commit is rolled back if it fails."""
    db = open_session(settings)
    try:
        yield db
    except Exception:
        db.rollback()
        raise
    finally:
        db.close()


DbDep = Annotated[Session, Depends(get_db)]


async def get_current_user(request: HTTPConnection) -> Principal:
    """The caller that ``backend.api.access.authorize`` authenticated for this request."""
    user = getattr(request.state, "user", None)
    if user is None:  # only a route listed as public in the access table gets here
        raise HTTPException(401, "log in first", headers={"WWW-Authenticate": "Bearer"})
    return user


CurrentUserDep = Annotated[Principal, Depends(get_current_user)]


async def get_actor(user: CurrentUserDep) -> str:
    """Who the audit trail names for this request: the authenticated user."""
    return user.username


ActorDep = Annotated[str, Depends(get_actor)]
