"""Typed dependencies the routes declare: settings and a database session per request."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Request
from sqlalchemy.orm import Session

from backend.config import Settings
from backend.db.session import open_session


def get_app_settings(request: Request) -> Settings:
    return request.app.state.settings


SettingsDep = Annotated[Settings, Depends(get_app_settings)]


def get_db(settings: SettingsDep) -> Iterator[Session]:
    db = open_session(settings)
    try:
        yield db
    finally:
        db.close()


DbDep = Annotated[Session, Depends(get_db)]


def get_actor(settings: SettingsDep) -> str:
    """Who the audit trail names for this request (the configured local user until roles exist)."""
    return settings.local_user


ActorDep = Annotated[str, Depends(get_actor)]
