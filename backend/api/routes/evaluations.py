"""Scripted evaluation over REST: the twin of `tlfd evaluate` (runs as a job)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request, status
from pydantic import BaseModel, Field, model_validator

from backend.api.deps import ActorDep, DbDep, SettingsDep
from backend.api.schemas import ErrorOut, JobStarted
from backend.demonstrations import parse_bundle
from backend.services.evaluation import check_evaluable, run_evaluation
from backend.services.sessions import load_demonstrations

router = APIRouter(prefix="/api/v1/evaluations", tags=["evaluation"])


class EvaluationRequest(BaseModel):
    """Training and test data: stored session ids, or bundles inline (tlfd.demonstration/1)."""

    train_sessions: list[str] = Field(default_factory=list, max_length=1000)
    test_sessions: list[str] = Field(default_factory=list, max_length=1000)
    train: list[dict[str, Any]] = Field(
        default_factory=list, max_length=200, description="Inline training bundles."
    )
    test: list[dict[str, Any]] = Field(
        default_factory=list, max_length=200, description="Inline test bundles."
    )
    preset: str = Field("default", pattern="^(default|paper)$")
    k: int | None = Field(None, ge=1, le=50)
    threshold: float | None = Field(None, ge=0)
    model_id: int | None = Field(
        None, description="Score this stored (e.g. repaired) model instead of learning one."
    )

    @model_validator(mode="after")
    def _has_data(self) -> EvaluationRequest:
        if not (self.train_sessions or self.train) or not (self.test_sessions or self.test):
            raise ValueError(
                "give training and test data: train_sessions/train and test_sessions/test"
            )
        return self


@router.post(
    "",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=JobStarted,
    responses={404: {"model": ErrorOut}, 422: {"model": ErrorOut}, 429: {"model": ErrorOut}},
    summary="Evaluate: segmentation, skill/behavior clustering and policy accuracy (the spec's JSON; poll the job)",
)
def start_evaluation(
    body: EvaluationRequest, request: Request, db: DbDep, settings: SettingsDep, actor: ActorDep
) -> JobStarted:
    train = (
        load_demonstrations(db, body.train_sessions, include_annotations=True)
        if body.train_sessions
        else []
    )
    test = (
        load_demonstrations(db, body.test_sessions, include_annotations=True)
        if body.test_sessions
        else []
    )
    train += [parse_bundle(b) for b in body.train]
    test += [parse_bundle(b) for b in body.test]
    check_evaluable(train, test)
    job_id = request.app.state.jobs.submit(
        kind="evaluate",
        params=body.model_dump(exclude={"train", "test"})
        | {"n_train": len(train), "n_test": len(test)},
        actor=actor,
        fn=lambda progress: run_evaluation(
            settings,
            train=train,
            test=test,
            preset=body.preset,
            k=body.k,
            threshold=body.threshold,
            model_id=body.model_id,
            progress=progress,
        ),
    )
    return JobStarted(job_id=job_id, status_url=f"/api/v1/jobs/{job_id}")
