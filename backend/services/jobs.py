"""Long-running work (learning, evaluation) as jobs with progress a client can poll.

A job runs in a worker thread of the service process; its row in ``jobs`` carries the stage
and fraction done. The job's result is written in the same transaction as its status, so a
job is either ``succeeded`` with its result or not. A process that dies mid-job leaves a
``running`` row behind: :func:`fail_interrupted_jobs` (called at start-up) reports those as
failed, ready to be rerun.
"""

from __future__ import annotations

import threading
import time
import traceback
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, cast

from sqlalchemy import CursorResult, select, update
from sqlalchemy.orm import Session

from backend.config import Settings
from backend.db.models import Job, utcnow
from backend.db.session import session_scope

ProgressFn = Callable[[str, float], None]
JobFn = Callable[[ProgressFn], dict[str, Any]]

INTERRUPTED = "interrupted: the service stopped while this job ran; start it again"


class JobNotFoundError(LookupError):
    def __init__(self, job_id: int) -> None:
        super().__init__(f"no job {job_id}")


class TooManyJobsError(RuntimeError):
    """More jobs are waiting than the configured limit: refuse rather than queue forever."""


def fail_interrupted_jobs(db: Session) -> int:
    # SQLAlchemy types execute() as Result; an UPDATE's result is a CursorResult (rowcount).
    res = cast(
        CursorResult[Any],
        db.execute(
            update(Job)
            .where(Job.status.in_(("queued", "running")))
            .values(status="failed", error=INTERRUPTED, updated_at=utcnow())
        ),
    )
    return int(res.rowcount or 0)


def get_job(db: Session, job_id: int) -> Job:
    job = db.get(Job, job_id)
    if job is None:
        raise JobNotFoundError(job_id)
    return job


def list_jobs(db: Session, *, limit: int = 100) -> list[Job]:
    return list(db.scalars(select(Job).order_by(Job.id.desc()).limit(limit)))


def complete_job(db: Session, job_id: int, result: dict[str, Any]) -> None:
    """Mark a job succeeded inside the caller's transaction, so its result (a stored model, say)
    and its status land together: a crash leaves neither or both."""
    db.execute(
        update(Job)
        .where(Job.id == job_id)
        .values(status="succeeded", progress=1.0, stage="done", result=result, updated_at=utcnow())
    )


class JobProgress:
    """The progress callback a job's function gets: ``progress(stage, fraction)``; ``job_id``
    names the job, for work that completes it in its own transaction (:func:`complete_job`)."""

    def __init__(self, settings: Settings, job_id: int) -> None:
        self._settings = settings
        self.job_id = job_id
        self._last = (0.0, "")

    def __call__(self, stage: str, fraction: float) -> None:
        now = time.monotonic()
        # Throttle writes: a stage change or a quarter second, whichever comes first.
        if stage == self._last[1] and now - self._last[0] < 0.25:
            return
        self._last = (now, stage)
        with session_scope(self._settings) as db:
            db.execute(
                update(Job)
                .where(Job.id == self.job_id)
                .values(
                    stage=stage, progress=float(min(max(fraction, 0.0), 1.0)), updated_at=utcnow()
                )
            )


class JobRunner:
    """Runs jobs one at a time (learning is CPU-bound on 2 cores) and records their progress."""

    def __init__(self, settings: Settings, *, max_workers: int = 1, max_pending: int = 8) -> None:
        self._settings = settings
        self._pool = ThreadPoolExecutor(max_workers=max_workers, thread_name_prefix="tlfd-job")
        self._pending = 0
        self._lock = threading.Lock()
        self._max_pending = max_pending

    def submit(self, *, kind: str, params: dict[str, Any], actor: str, fn: JobFn) -> int:
        with self._lock:
            if self._pending >= self._max_pending:
                raise TooManyJobsError(
                    f"{self._pending} jobs are already waiting; try again when one has finished"
                )
            self._pending += 1
        with session_scope(self._settings) as db:
            job = Job(kind=kind, params=params, created_by=actor, status="queued")
            db.add(job)
            db.flush()
            job_id = job.id
        self._pool.submit(self._run, job_id, fn)
        return job_id

    def _run(self, job_id: int, fn: JobFn) -> None:
        progress = JobProgress(self._settings, job_id)
        try:
            with session_scope(self._settings) as db:
                db.execute(
                    update(Job)
                    .where(Job.id == job_id)
                    .values(status="running", updated_at=utcnow())
                )
            result = fn(progress)
            with session_scope(self._settings) as db:
                complete_job(db, job_id, result)
        except Exception as exc:
            detail = f"{type(exc).__name__}: {exc}"
            traceback.print_exc()
            with session_scope(self._settings) as db:
                db.execute(
                    update(Job)
                    .where(Job.id == job_id)
                    .values(status="failed", error=detail, updated_at=utcnow())
                )
        finally:
            with self._lock:
                self._pending -= 1

    def shutdown(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)
