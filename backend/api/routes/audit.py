"""The audit trail, read only: who did what to which session, model or participant, and when."""

from __future__ import annotations

from fastapi import APIRouter, Query
from pydantic import BaseModel

from backend.api.deps import DbDep
from backend.services.audit import list_audit

router = APIRouter(prefix="/api/v1/audit", tags=["audit"])


class AuditOut(BaseModel):
    id: int
    at: str
    actor: str
    action: str
    target_type: str
    target_id: str
    detail: dict[str, object]


@router.get("", response_model=list[AuditOut], summary="Audit entries, newest first")
def read_audit(
    db: DbDep,
    target_type: str | None = Query(None, max_length=32, description="session, model, user, ..."),
    target_id: str | None = Query(None, max_length=200),
    limit: int = Query(100, ge=1, le=1000),
) -> list[AuditOut]:
    return [
        AuditOut(
            id=e.id,
            at=e.at.isoformat(),
            actor=e.actor,
            action=e.action,
            target_type=e.target_type,
            target_id=e.target_id,
            detail=e.detail or {},
        )
        for e in list_audit(db, target_type=target_type, target_id=target_id, limit=limit)
    ]
