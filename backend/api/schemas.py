"""Wire messages of the REST API (pydantic), in one place."""

from __future__ import annotations

from pydantic import BaseModel, Field


class ErrorOut(BaseModel):
    detail: str = Field(description="What is wrong, naming the field and where it is.")
    path: str | None = Field(
        default=None, description="Where in the input, e.g. robot_joints.frames[812]."
    )


class Health(BaseModel):
    status: str
    version: str
    database: str
    sessions: int
    ready: bool = Field(
        description="False while the service still warms up at start-up (the phrase embedder "
        "and the active model's policy): suggestions asked now wait for it."
    )


class TrialOut(BaseModel):
    index: int
    start_s: float
    end_s: float


class SessionOut(BaseModel):
    id: str
    participant: str
    wizard: str
    recorded_at: str | None
    duration_s: float
    n_trials: int
    n_robot_phrases: int
    n_child_phrases: int
    n_events: int
    has_annotations: bool
    imported_at: str


class SessionDetailOut(SessionOut):
    trials: list[TrialOut]


class SessionImported(BaseModel):
    id: str
    n_trials: int
    replaced: bool
    sha256: str


class JobStarted(BaseModel):
    job_id: int
    status_url: str


class JobOut(BaseModel):
    id: int
    kind: str
    status: str = Field(description="queued | running | succeeded | failed")
    stage: str
    progress: float = Field(ge=0, le=1)
    result: dict | None
    error: str | None
    created_by: str
    created_at: str
    updated_at: str
