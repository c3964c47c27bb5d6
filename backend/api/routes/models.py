"""Learned models: start learning (a background job), list versions, read a model's tree."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, Request, status
from pydantic import BaseModel, Field

from backend.api.deps import ActorDep, DbDep, SettingsDep
from backend.api.schemas import ErrorOut, JobStarted
from backend.config import Settings
from backend.services import models as service
from backend.services.jobs import JobProgress
from backend.services.sessions import session_ids

router = APIRouter(prefix="/api/v1/models", tags=["models"])


class LearnRequest(BaseModel):
    sessions: list[str] | None = Field(
        default=None, description="Session ids to learn from (default: all stored)."
    )
    preset: str = Field(
        default="default", description="'default' or 'paper' (the method exactly as published)."
    )
    params: dict[str, Any] = Field(
        default_factory=dict, description="Overrides of LearningParams fields."
    )
    name: str = Field(default="", max_length=200)


@router.post(
    "",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=JobStarted,
    responses={422: {"model": ErrorOut}, 429: {"model": ErrorOut}},
    summary="Learn a new model from stored sessions (runs as a job; poll /api/v1/jobs/{id})",
)
def learn(
    body: LearnRequest, request: Request, settings: SettingsDep, actor: ActorDep, db: DbDep
) -> JobStarted:
    from backend.learning.pipeline import LearningParams

    params = {**body.params, "preset": body.preset}
    try:
        LearningParams.from_dict(params)  # refuse bad parameters now, not in the job
    except (TypeError, ValueError) as exc:  # an unknown preset or parameter, a bad value
        raise HTTPException(422, detail=f"learning parameters: {exc}") from exc
    if body.sessions:
        missing = sorted(set(body.sessions) - set(session_ids(db)))
        if missing:
            raise service.NothingToLearnError(f"unknown sessions: {', '.join(missing)}")
    runner = request.app.state.jobs
    job_id = runner.submit(
        kind="learn",
        params=body.model_dump(),
        actor=actor,
        fn=lambda progress: _learn_job(settings, body, params, actor, progress),
    )
    return JobStarted(job_id=job_id, status_url=f"/api/v1/jobs/{job_id}")


def _learn_job(
    settings: Settings,
    body: LearnRequest,
    params: dict[str, Any],
    actor: str,
    progress: JobProgress,
) -> dict[str, Any]:
    # The job completes in the model's own transaction: a crash leaves no model or a done job.
    learned = service.learn_model(
        settings,
        session_keys=body.sessions,
        params=params,
        name=body.name,
        actor=actor,
        progress=progress,
        job_id=progress.job_id,
    )
    return learned.as_job_result()


@router.get("", summary="List model versions")
def list_models(db: DbDep) -> list[dict[str, Any]]:
    return service.list_versions(db)


@router.get(
    "/{model_id}",
    responses={404: {"model": ErrorOut}},
    summary="A model as target skills -> behaviors -> actions",
)
def get_model(model_id: int, db: DbDep) -> dict[str, Any]:
    return service.model_tree(db, model_id)


@router.get(
    "/{model_id}/actions/{action_id}",
    responses={404: {"model": ErrorOut}},
    summary="One action with its joint segment (metres, demonstrator's body frame)",
)
def get_action(model_id: int, action_id: int, db: DbDep) -> dict[str, Any]:
    return service.model_action(db, model_id, action_id)


@router.post(
    "/{model_id}/activate",
    status_code=status.HTTP_204_NO_CONTENT,
    responses={404: {"model": ErrorOut}, 409: {"model": ErrorOut}},
    summary="Make this version the one the console uses",
)
def activate(model_id: int, db: DbDep, actor: ActorDep) -> None:
    service.activate_version(db, model_id, actor=actor)
    db.commit()
