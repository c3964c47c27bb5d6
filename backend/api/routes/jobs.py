"""Jobs: poll the progress of learning and evaluation runs."""

from __future__ import annotations

from fastapi import APIRouter

from backend.api.deps import DbDep
from backend.api.schemas import ErrorOut, JobOut
from backend.db.models import Job
from backend.services import jobs as service

router = APIRouter(prefix="/api/v1/jobs", tags=["jobs"])


def job_out(job: Job) -> JobOut:
    return JobOut(
        id=job.id,
        kind=job.kind,
        status=job.status,
        stage=job.stage,
        progress=job.progress,
        result=job.result,
        error=job.error,
        created_by=job.created_by,
        created_at=job.created_at.isoformat(),
        updated_at=job.updated_at.isoformat(),
    )


@router.get("", response_model=list[JobOut], summary="Recent jobs, newest first")
def list_jobs(db: DbDep) -> list[JobOut]:
    return [job_out(j) for j in service.list_jobs(db)]


@router.get(
    "/{job_id}",
    response_model=JobOut,
    responses={404: {"model": ErrorOut}},
    summary="One job's progress",
)
def get_job(job_id: int, db: DbDep) -> JobOut:
    return job_out(service.get_job(db, job_id))
