"""Cluster repair of a model version: a server-side draft edited by typed operations.

Every change names the draft revision it was made on (``If-Match: <revision>`` or a
``revision`` field) and is refused with 409 when the draft moved on, so two therapists never
overwrite each other. Saving creates a new version (parent = the draft's base).
"""

from __future__ import annotations

from typing import Any, Literal

from fastapi import APIRouter, Header, Request, Response, status
from pydantic import BaseModel, Field

from backend.api.deps import ActorDep, DbDep, SettingsDep
from backend.api.errors import STATUS_OF_ERROR
from backend.api.schemas import ErrorOut, JobStarted
from backend.services import repairs as service
from backend.services.embedding import shared_embedder
from backend.services.models import version_summary

# The repair service's errors, in the one table every route answers from.
STATUS_OF_ERROR.update(
    {
        service.RepairNotFoundError: 404,
        service.RepairConflictError: 409,
        service.RepairInvalidError: 422,
        service.ImpactUnavailableError: 409,
    }
)

router = APIRouter(prefix="/api/v1/models", tags=["repairs"])

ERRORS: dict[int | str, dict[str, Any]] = {
    404: {"model": ErrorOut},
    409: {"model": ErrorOut},
    422: {"model": ErrorOut},
    428: {"model": ErrorOut},
}


class Revisioned(BaseModel):
    revision: int | None = Field(
        default=None, ge=0, description="The draft revision this change was made on."
    )


class OpRequest(Revisioned):
    op: service.RepairOp


class SaveRequest(Revisioned):
    name: str | None = Field(default=None, max_length=200)


class SaveResponse(BaseModel):
    version: dict[str, Any]
    draft_id: int


def _revision(body: Revisioned | None, if_match: str | None) -> int:
    """The revision the client last saw: the body's field, else the If-Match header."""
    if body is not None and body.revision is not None:
        return body.revision
    if if_match is not None:
        try:
            return int(if_match.strip().strip('"').removeprefix("W/").strip('"'))
        except ValueError:
            raise service.RepairInvalidError(
                f"If-Match must be a draft revision, not {if_match!r}"
            ) from None
    raise _PreconditionRequired()


class _PreconditionRequired(Exception):
    def __str__(self) -> str:
        return "send the draft revision you last saw (a 'revision' field or an If-Match header)"


STATUS_OF_ERROR[_PreconditionRequired] = 428


def _etag(response: Response, view: dict[str, Any]) -> dict[str, Any]:
    response.headers["ETag"] = f'"{view["draft"]["revision"]}"'
    return view


@router.post(
    "/{model_id}/drafts",
    responses=ERRORS,
    summary="Start a repair draft on this version, or resume the open one (201 when new)",
)
def start_draft(model_id: int, response: Response, db: DbDep, actor: ActorDep) -> dict[str, Any]:
    draft, created = service.start_draft(db, model_id, actor=actor)
    view = service.draft_view(db, draft)
    db.commit()
    response.status_code = status.HTTP_201_CREATED if created else status.HTTP_200_OK
    return _etag(response, view)


@router.get(
    "/{model_id}/draft",
    responses=ERRORS,
    summary="The open draft: the tree with the draft applied, revision, undo/redo, changes",
)
def get_draft(model_id: int, response: Response, db: DbDep) -> dict[str, Any]:
    return _etag(response, service.draft_view(db, service.require_draft(db, model_id)))


@router.post(
    "/{model_id}/draft/ops",
    responses=ERRORS,
    summary="Apply one repair operation (reassign, reassign_new, hide, delete, restore, merge, "
    "split, rename_behavior, rename_skill)",
)
def apply_op(
    model_id: int,
    body: OpRequest,
    response: Response,
    db: DbDep,
    actor: ActorDep,
    if_match: str | None = Header(default=None),
) -> dict[str, Any]:
    view = service.apply_draft_op(
        db, model_id, body.op, revision=_revision(body, if_match), actor=actor
    )
    db.commit()
    return _etag(response, view)


def _move(
    model_id: int,
    step: Literal[-1, 1],
    body: Revisioned | None,
    if_match: str | None,
    db: Any,
    actor: str,
) -> dict[str, Any]:
    view = service.move_pointer(
        db, model_id, step=step, revision=_revision(body, if_match), actor=actor
    )
    db.commit()
    return view


@router.post("/{model_id}/draft/undo", responses=ERRORS, summary="Undo the last operation")
def undo(
    model_id: int,
    response: Response,
    db: DbDep,
    actor: ActorDep,
    body: Revisioned | None = None,
    if_match: str | None = Header(default=None),
) -> dict[str, Any]:
    return _etag(response, _move(model_id, -1, body, if_match, db, actor))


@router.post("/{model_id}/draft/redo", responses=ERRORS, summary="Redo the last undone operation")
def redo(
    model_id: int,
    response: Response,
    db: DbDep,
    actor: ActorDep,
    body: Revisioned | None = None,
    if_match: str | None = Header(default=None),
) -> dict[str, Any]:
    return _etag(response, _move(model_id, 1, body, if_match, db, actor))


@router.post(
    "/{model_id}/draft/save",
    status_code=status.HTTP_201_CREATED,
    response_model=SaveResponse,
    responses=ERRORS,
    summary="Save the draft as a new version (409 if a newer version was saved meanwhile)",
)
def save(
    model_id: int,
    db: DbDep,
    actor: ActorDep,
    body: SaveRequest | None = None,
    if_match: str | None = Header(default=None),
) -> SaveResponse:
    draft = service.require_draft(db, model_id)
    row = service.save_draft(
        db,
        model_id,
        revision=_revision(body, if_match),
        actor=actor,
        name=body.name if body else None,
    )
    out = SaveResponse(version=version_summary(row), draft_id=draft.id)
    db.commit()
    return out


@router.post(
    "/{model_id}/draft/rebase",
    responses=ERRORS,
    summary="Move the draft onto the newest version of the model (operations that no longer "
    "apply are reported in 'skipped')",
)
def rebase(
    model_id: int,
    response: Response,
    db: DbDep,
    actor: ActorDep,
    body: Revisioned | None = None,
    if_match: str | None = Header(default=None),
) -> dict[str, Any]:
    view = service.rebase_draft(db, model_id, revision=_revision(body, if_match), actor=actor)
    db.commit()
    return _etag(response, view)


@router.delete(
    "/{model_id}/draft",
    status_code=status.HTTP_204_NO_CONTENT,
    responses=ERRORS,
    summary="Discard the open draft (the stored model is unchanged)",
)
def discard(
    model_id: int, db: DbDep, actor: ActorDep, if_match: str | None = Header(default=None)
) -> None:
    revision = _revision(None, if_match) if if_match is not None else None
    service.discard_draft(db, model_id, revision=revision, actor=actor)
    db.commit()


@router.post(
    "/{model_id}/draft/impact",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=JobStarted,
    responses=ERRORS,
    summary="Measure the policy accuracy before and after the repair (a job; the result is then "
    "at GET .../draft/impact)",
)
def start_impact(
    model_id: int, request: Request, db: DbDep, settings: SettingsDep, actor: ActorDep
) -> JobStarted:
    draft = service.require_draft(db, model_id)
    key = {"model_id": model_id, "draft_id": draft.id, "revision": draft.revision}
    job_id = request.app.state.jobs.submit(
        kind=service.IMPACT_JOB,
        params=key,
        actor=actor,
        fn=lambda progress: service.measure_impact(settings, progress=progress, **key),
    )
    return JobStarted(job_id=job_id, status_url=f"/api/v1/jobs/{job_id}")


@router.get(
    "/{model_id}/draft/impact",
    responses=ERRORS,
    summary="The latest impact measured for the draft's current revision (status, result)",
)
def get_impact(model_id: int, db: DbDep) -> dict[str, Any]:
    draft = service.require_draft(db, model_id)
    return service.latest_impact(db, draft)


@router.get(
    "/{model_id}/audit",
    responses={404: {"model": ErrorOut}},
    summary="The audit trail of this model's line: who did what, when (newest first)",
)
def audit(model_id: int, db: DbDep, limit: int = 500) -> list[dict[str, Any]]:
    return service.audit_trail(db, model_id, limit=max(1, min(limit, 5000)))


@router.get(
    "/{model_id}/skills/{skill}/map",
    responses={404: {"model": ErrorOut}, 422: {"model": ErrorOut}},
    summary="A picture of one skill's clusters: its actions in the plane, the distances its "
    "behaviors were cut on kept (metric MDS; the open draft's membership), each with its "
    "nearest actions",
)
def skill_map(model_id: int, skill: int, db: DbDep, settings: SettingsDep) -> dict[str, Any]:
    embedder = shared_embedder(settings.embedding_model)
    return service.skill_map(db, model_id, skill, embedder=embedder)
