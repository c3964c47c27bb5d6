"""The robot: perform a stored action or behavior, replay a trial, emergency stop, status."""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

from fastapi import APIRouter, Request, status
from pydantic import BaseModel, Field, model_validator

from backend.api.deps import DbDep
from backend.api.schemas import ErrorOut
from backend.services.models import model_action
from backend.services.policy import action_to_perform
from backend.services.sessions import load_demonstration

router = APIRouter(prefix="/api/v1/robot", tags=["robot"])
ERRORS: dict[int | str, dict[str, Any]] = {
    404: {"model": ErrorOut},
    409: {"model": ErrorOut},
    422: {"model": ErrorOut},
    503: {"model": ErrorOut},
}


class PerformRequest(BaseModel):
    model_id: int
    action_id: int | None = Field(
        None, description="A stored action of the model (replay it exactly)."
    )
    behavior_id: int | None = Field(
        None, description="A behavior: the robot performs one of its typical actions."
    )

    @model_validator(mode="after")
    def _one(self) -> PerformRequest:
        if (self.action_id is None) == (self.behavior_id is None):
            raise ValueError("give exactly one of action_id or behavior_id")
        return self


class ReplayTrialRequest(BaseModel):
    session_id: str = Field(min_length=1, max_length=200)
    trial_index: int = Field(ge=0)


@router.get("/status", summary="Is the robot bridge connected, and where is its 3D view")
def robot_status(request: Request) -> dict[str, Any]:
    return asdict(request.app.state.robot.status())


@router.post(
    "/perform", responses=ERRORS, summary="Perform a stored action, or a behavior's typical action"
)
async def perform(body: PerformRequest, request: Request, db: DbDep) -> dict[str, Any]:
    if body.action_id is not None:
        action = model_action(db, body.model_id, body.action_id)
    else:
        action = action_to_perform(
            db, request.app.state.policies, body.model_id, body.behavior_id or 0
        )
    report = await request.app.state.robot.perform_action(
        joints=action["joints"],
        rate_hz=action["rate_hz"],
        phrase=action["phrase"],
        label=f"model{body.model_id}/action{action['id']}",
    )
    return {"action": {k: v for k, v in action.items() if k != "joints"}, "report": report}


@router.post(
    "/replay-trial",
    responses=ERRORS,
    summary="Replay a whole stored trial (robot stream and phrases)",
)
async def replay_trial(body: ReplayTrialRequest, request: Request, db: DbDep) -> dict[str, Any]:
    demo = load_demonstration(db, body.session_id, include_annotations=False)
    trials = demo.trials()
    if body.trial_index >= len(trials):
        from backend.services.sessions import SessionNotFoundError

        raise SessionNotFoundError(f"{body.session_id} trial {body.trial_index}")
    span = trials[body.trial_index]
    stream = demo.robot_joints
    frames = stream.window(span.start_s, span.end_s)
    t_first = stream.t0 + stream.index_at(span.start_s) / stream.rate_hz
    speech = [
        (p.text, max(0.0, p.start - t_first))
        for p in demo.robot_phrases
        if span.start_s <= p.start < span.end_s
    ]
    joints = [
        None if all(v != v for v in row) else [None if v != v else v for v in row]
        for row in frames.tolist()
    ]
    report = await request.app.state.robot.perform_trial(
        joints=joints,
        rate_hz=stream.rate_hz,
        speech=speech,
        label=f"{body.session_id}/trial{body.trial_index}",
    )
    return {"frames": len(joints), "utterances": len(speech), "report": report}


@router.post(
    "/stop",
    status_code=status.HTTP_204_NO_CONTENT,
    responses=ERRORS,
    summary="Emergency stop: halt and go to rest",
)
async def stop(request: Request) -> None:
    await request.app.state.robot.stop()


@router.post(
    "/resume",
    status_code=status.HTTP_204_NO_CONTENT,
    responses=ERRORS,
    summary="Resume after a stop",
)
async def resume(request: Request) -> None:
    await request.app.state.robot.resume()
