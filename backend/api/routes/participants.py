"""Participants' data, by pseudonymous code: list, export everything about one, delete one."""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

from fastapi import APIRouter, Path
from fastapi.responses import JSONResponse
from pydantic import BaseModel

from backend.api.deps import ActorDep, DbDep
from backend.api.schemas import ErrorOut
from backend.services import participants as service

router = APIRouter(prefix="/api/v1/participants", tags=["participants"])
Code = Path(max_length=64, description="The participant's pseudonymous code")


class ParticipantOut(BaseModel):
    code: str
    n_sessions: int
    created_at: str


class DeletionOut(BaseModel):
    n_sessions: int
    n_records: int
    n_models_withdrawn: int
    withdrawn_model_ids: list[int]


@router.get("", response_model=list[ParticipantOut], summary="Participants (pseudonymous codes)")
def list_participants(db: DbDep) -> list[ParticipantOut]:
    return [ParticipantOut(**asdict(p)) for p in service.list_participants(db)]


@router.get(
    "/{code}/export",
    responses={404: {"model": ErrorOut}},
    summary="Everything stored about one participant, as one JSON document",
)
def export_participant(db: DbDep, actor: ActorDep, code: str = Code) -> JSONResponse:
    doc: dict[str, Any] = service.export_participant(db, code, actor=actor)
    db.commit()
    return JSONResponse(
        doc, headers={"Content-Disposition": f'attachment; filename="participant-{code}.json"'}
    )


@router.delete(
    "/{code}",
    response_model=DeletionOut,
    responses={404: {"model": ErrorOut}},
    summary="Delete a participant and everything derived from them; withdraw models learned "
    "from them (relearn from the withdrawn model's remaining sessions)",
)
def delete_participant(db: DbDep, actor: ActorDep, code: str = Code) -> DeletionOut:
    report = service.delete_participant(db, code, actor=actor)
    db.commit()
    return DeletionOut(**asdict(report))
