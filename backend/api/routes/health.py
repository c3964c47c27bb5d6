from __future__ import annotations

from fastapi import APIRouter
from sqlalchemy import func, select

from backend import __version__
from backend.api.deps import DbDep, SettingsDep
from backend.api.schemas import Health
from backend.db.models import TherapySession

router = APIRouter(tags=["health"])


@router.get("/health", response_model=Health, summary="Liveness and store check")
def health(db: DbDep, settings: SettingsDep) -> Health:
    n = db.scalar(select(func.count()).select_from(TherapySession)) or 0
    return Health(status="ok", version=__version__, database=db.get_bind().dialect.name, sessions=n)
