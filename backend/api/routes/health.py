from __future__ import annotations

from fastapi import APIRouter, Request
from sqlalchemy import func, select

from backend import __version__
from backend.api.deps import DbDep, SettingsDep
from backend.api.schemas import Health
from backend.db.models import TherapySession

router = APIRouter(tags=["health"])


@router.get("/health", response_model=Health, summary="Liveness and store check")
def health(request: Request, db: DbDep, settings: SettingsDep) -> Health:
    n = db.scalar(select(func.count()).select_from(TherapySession)) or 0
    policies = getattr(request.app.state, "policies", None)
    return Health(
        status="ok",
        version=__version__,
        database=db.get_bind().dialect.name,
        sessions=n,
        ready=policies is not None and not policies.warming,
    )
